"""soijax.faults: ``SOIJAX_KILL_AT=POINT:N`` SIGKILLs the process at exactly the N-th pass of
POINT (counted per point), and nowhere else; unset, nothing happens; a malformed value is
refused in one line naming the variable. The library's points inside a write leave what a
kill there leaves: an atomic write's temporary file, a log's torn last line."""

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from soijax import faults

ROOT = Path(__file__).resolve().parent.parent

# soijax/faults.py alone (it imports nothing of soijax), so that the subprocess starts in a blink
COUNT = f"""
import importlib.util, sys
spec = importlib.util.spec_from_file_location("faults", {str(ROOT / "soijax" / "faults.py")!r})
faults = importlib.util.module_from_spec(spec)
spec.loader.exec_module(faults)
for i in range(1, 6):
    print(i, flush=True)
    faults.checkpoint("train.epoch")
    faults.checkpoint("generate.chunk")  # another point: not counted
print("done", flush=True)
"""


def _run(code, kill_at=None, cwd=None, timeout=120):
    env = {k: v for k, v in os.environ.items() if k != faults.ENV}
    if kill_at is not None:
        env[faults.ENV] = kill_at
    env["PYTHONPATH"] = str(ROOT)
    # the timeout only guards against a hang; the checks read the exit status and the output
    return subprocess.run(
        [sys.executable, "-c", code], env=env, cwd=cwd, capture_output=True, text=True, timeout=timeout
    )


@pytest.mark.parametrize("n", [1, 3, 5])
def test_the_process_dies_at_exactly_the_nth_pass(n):
    p = _run(COUNT, f"train.epoch:{n}")
    assert p.returncode == -signal.SIGKILL, p.stderr
    assert p.stdout.split() == [str(i) for i in range(1, n + 1)]


def test_other_points_and_an_unset_variable_do_nothing():
    for kill_at in (None, "", "evaluate.chunk:1", "train.epoch:6"):  # never reached, or never the 6th time
        p = _run(COUNT, kill_at)
        assert p.returncode == 0 and p.stdout.split() == ["1", "2", "3", "4", "5", "done"], (kill_at, p.stderr)


@pytest.mark.parametrize(
    "value",
    ["train.epoch", "train.epoch:0", "train.epoch:-1", "train.epoch:x", "train.epochs:1", ":1", "1", "train.epoch:1:2"],
)
def test_a_malformed_value_is_refused_in_one_line(value):
    with pytest.raises(ValueError) as e:
        faults.parse(value)
    assert str(e.value).startswith(f"SOIJAX_KILL_AT={value!r} is not POINT:N") and "\n" not in str(e.value)
    assert all(point in str(e.value) for point in faults.POINTS)


def test_a_command_refuses_a_malformed_value_at_its_first_point(tmp_path):
    """The first point `soijax generate` reaches is meta.json's write, before any episode."""
    args = ["--quiet", "generate", str(tmp_path / "d"), "--data.n_episodes", "1", "--data.backend", "mujoco"]
    p = _run(f"import sys; from soijax import cli; sys.exit(cli.main({args!r}))", "generate.chunk=1")
    assert p.returncode == 2, p.stderr
    assert p.stderr.strip() == (
        "soijax generate: error: SOIJAX_KILL_AT='generate.chunk=1' is not POINT:N (N >= 1, "
        "the N-th time POINT is reached; POINT one of " + ", ".join(faults.POINTS) + ")"
    )
    assert not list((tmp_path / "d").glob("episodes_*"))


def test_a_kill_inside_an_atomic_write_leaves_the_old_files_and_a_temporary_one(tmp_path):
    code = """
from soijax.fileio import atomic_write_bytes
atomic_write_bytes("a.bin", b"first")
atomic_write_bytes("b.bin", b"second")  # killed here: its temporary file written, not renamed
atomic_write_bytes("c.bin", b"never")
"""
    p = _run(code, "fileio.write:2", cwd=tmp_path)
    assert p.returncode == -signal.SIGKILL, p.stderr
    names = sorted(x.name for x in tmp_path.iterdir())
    assert names[1:] == ["a.bin"] and names[0].startswith(".b.bin.") and names[0].endswith(".tmp"), names
    assert (tmp_path / "a.bin").read_bytes() == b"first" and (tmp_path / names[0]).read_bytes() == b"second"


def test_a_kill_in_the_middle_of_an_append_tears_the_last_line(tmp_path):
    from soijax.tasks import evaluation as E

    code = """
from pathlib import Path
from soijax.tasks.evaluation import _append
_append(Path("log.jsonl"), [{"kind": "header"}])
_append(Path("log.jsonl"), [{"kind": "trial", "index": 0}, {"kind": "trial", "index": 1}])  # killed in its last line
"""
    p = _run(code, "evaluate.append:2", cwd=tmp_path)
    assert p.returncode == -signal.SIGKILL, p.stderr
    log = tmp_path / "log.jsonl"
    whole = b'{"kind":"header"}\n{"kind":"trial","index":0}\n'
    line = b'{"kind":"trial","index":1}\n'
    assert log.read_bytes() == whole + line[: len(line) // 2]  # the append's lines but the last, and half of that
    got = E.read_log(log)
    assert got["header"] == {"kind": "header"} and sorted(got["trials"]) == [0]
    E._append(log, [{"kind": "trial", "index": 1}])  # the next append cuts the torn line off first
    assert log.read_bytes() == whole + line
