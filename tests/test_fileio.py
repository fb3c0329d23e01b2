"""The versioned msgpack container of checkpoints and training state: round trip and every refusal."""

import msgpack
import numpy as np
import pytest

from soijax.fileio import UnsupportedVersion, read_msgpack, write_msgpack

KIND = "soijax-test-thing"


def _payload():
    rng = np.random.default_rng(0)
    return {
        "weights": {"w": rng.normal(size=(3, 4)).astype(np.float32), "b": np.arange(5, dtype=np.int32)},
        "name": "x",
        "epoch": 3,
        "loss": 0.125,
        "none": None,
        "list": [1, 2.5, "z"],
    }


def test_round_trip_is_bit_exact(tmp_path):
    payload = _payload()
    path = write_msgpack(tmp_path / "a.msgpack", KIND, 4, payload)
    assert not list(tmp_path.glob("*.tmp"))
    got = read_msgpack(path, KIND, (3, 4))
    for k in ("w", "b"):
        a, b = payload["weights"][k], got["weights"][k]
        assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
    assert {k: got[k] for k in ("name", "epoch", "loss", "none", "list")} == {
        "name": "x",
        "epoch": 3,
        "loss": 0.125,
        "none": None,
        "list": [1, 2.5, "z"],
    }


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="no thing at"):
        read_msgpack(tmp_path / "nope", KIND, (1,), what="thing")


def test_truncated_file(tmp_path):
    data = write_msgpack(tmp_path / "a.msgpack", KIND, 1, _payload()).read_bytes()
    for cut in (0, 1, 20, len(data) // 2, len(data) - 1):
        bad = tmp_path / f"cut{cut}"
        bad.write_bytes(data[:cut])
        with pytest.raises(ValueError, match=f"{bad} is not a readable thing \\(truncated or corrupted"):
            read_msgpack(bad, KIND, (1,), what="thing")


def test_foreign_files_name_what_they_are(tmp_path):
    other = write_msgpack(tmp_path / "other.msgpack", "soijax-other", 1, {})
    with pytest.raises(
        ValueError, match="is not a thing: its format is 'soijax-other', a thing is 'soijax-test-thing'"
    ):
        read_msgpack(other, KIND, (1,), what="thing")
    for name, blob in {"list": msgpack.packb([1, 2]), "map": msgpack.packb({"a": 1}), "int": msgpack.packb(3)}.items():
        p = tmp_path / name
        p.write_bytes(blob)
        with pytest.raises(ValueError, match="carries no soijax format tag"):
            read_msgpack(p, KIND, (1,), what="thing")


@pytest.mark.parametrize("found, fix", [(1, "older soijax: make it again"), (9, "newer soijax: upgrade")])
def test_unsupported_version_names_the_version_and_the_fix(tmp_path, found, fix):
    path = write_msgpack(tmp_path / "a.msgpack", KIND, found, {})
    with pytest.raises(UnsupportedVersion) as err:
        read_msgpack(path, KIND, (2, 3), what="thing")
    e = err.value
    assert isinstance(e, ValueError) and e.found == found and e.supported == (2, 3) and e.kind == KIND
    assert f"thing version {found} is not supported" in str(e) and "reads version 2, 3" in str(e) and fix in str(e)
