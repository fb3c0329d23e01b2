"""The models shipped in soijax/assets/models/: what experiments/make_models.sh makes, each on its object."""

import json
import re
from pathlib import Path

import pytest

from soijax.costs import CostConfig
from soijax.models import GNN, ModelConfig, TrainConfig, load_model
from soijax.sim.objects import FABRIC_RANGES, ON_TABLE, PRESETS, preset
from soijax.tasks.evaluation import MODELS, check_scene, default_model
from soijax.tasks.servoing import DEMO_CHECKPOINT

ROOT = Path(__file__).resolve().parent.parent
RECIPE = ROOT / "experiments" / "make_models.sh"


def _recipe_args():
    """``{size: {"--model.hidden": "64", ...}}`` and the generate options, read from the recipe itself."""
    text = RECIPE.read_text()
    sizes = {}
    for size, args in re.findall(r"^\s+(paper|small)\) args=\((.*?)\) ;;", text, re.M):
        words = args.split()
        sizes[size] = dict(zip(words[::2], words[1::2]))
    gen = {k: v1 or v2 for k, v1, v2 in re.findall(r"--data\.(\w+) (?:\$\{\w+:-(\d+)\}|(\d+))", text)}
    return sizes, gen


def _shipped():
    """The GNN checkpoints (OBJ-paper, OBJ-small); the baselines' files are checked below."""
    return sorted(p for p in MODELS.glob("*.msgpack") if p.stem.rsplit("-", 1)[1] in ("paper", "small"))


BASELINES = ("msm", "gdoom", "fem")


# Objects whose datasets and models are not yet remade with drawn physics (and, for the hem, its
# 1 ms step): their files still hold the fixed-physics recipe. The checks that need the remake are
# expected to fail, strictly, so the marks must go when `bash experiments/remake_table_objects.sh`
# has remade them (bag-table and collar-table are remade).
NOT_REMADE = {
    "hem-table": "not remade yet: its models predate its 1 ms step and drawn physics",
}
STALE_BASELINES = {("hem-table", "msm"), ("hem-table", "gdoom"), ("hem-table", "fem")}


def _stale(params, reason):
    return pytest.param(*params, marks=pytest.mark.xfail(strict=True, reason=reason))


def _losses(extra: dict):
    """(initial, fitted) held-out test loss a baseline's file records."""
    initial = extra.get("initial_test", (extra.get("initial") or {}).get("test"))
    return initial, extra.get("test", extra.get("best_test"))


@pytest.mark.parametrize(
    "obj, kind",
    [
        _stale((o, k), NOT_REMADE[o]) if (o, k) in STALE_BASELINES else (o, k)
        for o in sorted((*PRESETS, *ON_TABLE))
        for k in BASELINES
    ],
)
def test_shipped_baseline_is_fitted_on_its_objects_dataset(obj, kind):
    """Each baseline is shipped for each object, of its kind, on that object's scene, fitted on
    the dataset the object's GNN learned from, and better on held-out episodes than unfitted."""
    path = default_model(obj, kind=kind)
    fitted = load_model(path)
    assert fitted.model.kind == kind
    check_scene(fitted, obj, path)
    gnn = load_model(default_model(obj, "small"))
    assert fitted.extra["dataset_fingerprint"] == gnn.extra["dataset_fingerprint"]
    initial, test = _losses(fitted.extra)
    assert test < initial, f"{path}: held-out loss {test} not below the unfitted {initial}"
    history = json.loads(path.with_suffix(".history.json").read_text())
    assert len(history) >= 1 and all("val" in h for h in history)


@pytest.mark.parametrize("obj", [_stale((o,), NOT_REMADE[o]) if o in NOT_REMADE else o for o in sorted(ON_TABLE)])
def test_the_table_objects_models_learned_one_dataset_of_drawn_physics(obj):
    """The small GNN and every baseline of an object on a table: today's file format, the preset's
    scene as it is now with the ranges its episodes drew their physics from (FABRIC_RANGES, which
    `soijax generate --object` records), and one dataset (fingerprint), the recipe's."""
    from flax import serialization

    from soijax.models.files import FORMAT, VERSION

    paths = [default_model(obj, "small")] + [default_model(obj, kind=k) for k in BASELINES]
    fingerprints = set()
    for path in paths:
        raw = serialization.msgpack_restore(path.read_bytes())
        assert raw["format"] == FORMAT and raw["version"] == VERSION, path
        fitted = load_model(path)
        assert fitted.scene == preset(obj).scene(64), path  # loop, sim, bounds and the physics ranges
        assert fitted.scene.physics == FABRIC_RANGES and fitted.scene.physics.varied
        assert fitted.extra["dataset"] == f"runs/data/{obj}"  # experiments/make_models.sh's DATA
        fingerprints.add(fitted.extra["dataset_fingerprint"])
    assert len(fingerprints) == 1, fingerprints


def test_every_object_has_its_small_model_and_the_demo_uses_the_bags():
    for obj in (*PRESETS, *ON_TABLE):
        assert default_model(obj, "small").exists()
    assert DEMO_CHECKPOINT == default_model("bag", "small")


@pytest.mark.parametrize(
    "path",
    [_stale((p,), NOT_REMADE["hem-table"]) if p.stem == "hem-table-small" else p for p in _shipped()],
    ids=lambda p: p.stem,
)
def test_shipped_model_is_what_its_recipe_makes(path):
    obj, size = path.stem.rsplit("-", 1)
    sizes, gen = _recipe_args()
    ck = load_model(path)
    check_scene(ck, obj, path)  # the object's own scene and bounds
    assert ck.scene.object == obj and ck.scene.n_particles == 64
    want_m = ModelConfig(hidden=int(sizes[size].get("--model.hidden", ModelConfig().hidden)))
    assert ck.model == GNN(want_m, 64), "the model configuration the recipe gives"
    t = ck.extra["train_config"]
    want_t = TrainConfig(epochs=int(sizes[size].get("--train.epochs", TrainConfig().epochs)))
    assert t["epochs"] == want_t.epochs and t["batch_size"] == want_t.batch_size
    assert t["learning_rate"] == want_t.learning_rate and t["rollout_steps"] == want_t.rollout_steps
    assert ck.cost == CostConfig() == want_t.cost, "one cost for training and planning"
    assert re.fullmatch(r"[0-9a-f]{64}", ck.extra["dataset_fingerprint"])
    history = json.loads(path.with_suffix(".history.json").read_text())
    assert [h["epoch"] for h in history] == list(range(want_t.epochs)), "every epoch's history ships beside it"
    best = min(history, key=lambda h: h["val"])
    assert ck.extra["epoch"] == best["epoch"] and ck.extra["val_loss"] == pytest.approx(best["val"])
    assert gen == {
        "n_episodes": "600",
        "actions_per_episode": "20",
        "frames_per_action": "6",
        "batch_size": "600",
        "seed": "0",
    }


def test_a_model_is_refused_on_another_object():
    ck = load_model(DEMO_CHECKPOINT)
    with pytest.raises(ValueError, match="trained on bag .* not on the collar"):
        check_scene(ck, "collar", DEMO_CHECKPOINT)
    with pytest.raises(ValueError, match="records no scene"):
        check_scene(ck._replace(scene=None), "bag", DEMO_CHECKPOINT)


def test_shipped_gnn_files_read_bit_exactly_through_the_one_reader():
    """The shipped GNNs of the contact-free objects stay version-2 checkpoints (those of the table
    objects are of today's format); load_model gives their stored parameters bit for bit."""
    import jax
    import numpy as np
    from flax import serialization

    for path in _shipped():
        if path.stem.rsplit("-", 1)[0] in ON_TABLE:
            assert serialization.msgpack_restore(path.read_bytes())["version"] == 4, path
            assert load_model(path).model.kind == "gnn"
            continue
        raw = serialization.msgpack_restore(path.read_bytes())
        assert raw["format"] == "soijax-checkpoint" and raw["version"] == 2, path
        fitted = load_model(path)
        assert fitted.model.kind == "gnn" and fitted.model.n_particles == fitted.scene.n_particles
        want, got = raw["payload"]["params"], fitted.params
        assert jax.tree.structure(want) == jax.tree.structure(got)
        for a, b in zip(jax.tree.leaves(want), jax.tree.leaves(got)):
            assert a.dtype == b.dtype and np.asarray(a).tobytes() == np.asarray(b).tobytes()
