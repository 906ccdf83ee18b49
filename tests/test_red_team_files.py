"""Files that know what they are, and writers that replace nothing without asking.

Policy files and dynamics checkpoints record their task, env id, spaces and a checksum over
header and tensors: damaged, edited, non-finite or foreign files are refused with the file's
name, and a policy is refused on another task unless ``allow_other_task``. Every writer refuses
an existing output unless ``--overwrite``, checks its output before the work, and leaves
existing outputs byte-identical when it refuses or fails.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

import ssp_gym
from ssp_gym.cli import build_parser, main
from ssp_gym.dynamics import ControlAffineODE, ErrorBounds
from ssp_gym.file_identity import content_digest, with_checksum
from ssp_gym.policies import available_pretrained, load_policy, load_pretrained
from ssp_gym.policies.base import read_policy_file, write_policy_file

SHIPPED = Path(ssp_gym.__file__).parent / "policies" / "pretrained"
SHIPPED_MODELS = Path(ssp_gym.__file__).parent / "dynamics" / "pretrained"


def _tree(root: Path) -> dict[str, bytes]:
    """Every file under ``root`` with its bytes (what must stay identical)."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file()}


def _fails(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    try:
        rc = main(argv)
    except SystemExit as exc:
        rc = exc.code
    assert rc == 2
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    group = " ".join(argv[:2])  # a subcommand of a group (make-pretrained dynamics, dev ...)
    command = group if group in build_parser().commands else argv[0]
    assert len(lines) == 1 and lines[0].startswith(f"ssp-gym {command}: error: "), err
    return lines[0]


@pytest.fixture
def pick_bc(tmp_path: Path) -> Path:
    """A copy of the shipped BC policy of NeedlePick (float16 weights, current format)."""
    return Path(shutil.copy(SHIPPED / "bc-NeedlePick.pt", tmp_path / "policy.pt"))


def _model(tmp_path: Path) -> Path:
    model = ControlAffineODE.position_only(env_id="SSP/NeedleReach-v0", obs_dim=13,
                                           action_dim=5)
    model.bounds = ErrorBounds(e_sdot=np.full(3, 0.01), e_s=np.full(3, 0.001), E_sdot=0.03,
                               E_s=0.003, num_transitions=10)
    path = tmp_path / "model.pt"
    model.save(path)
    return path


def _flip_two_bytes(path: Path, needle: bytes, at: int = 100) -> None:
    data = bytearray(path.read_bytes())
    start = data.find(needle)
    assert start >= 0
    for i in (start + at, start + at + 1):
        data[i] ^= 0xFF
    path.write_bytes(bytes(data))


# ------------------------------------------------------------------ the shipped files
def test_every_shipped_file_is_current_and_knows_its_task() -> None:
    pairs = available_pretrained()
    assert len(pairs) == 12
    for algo, env_id in pairs:
        policy = load_pretrained(algo, env_id)  # checksum verified
        assert policy.identity["env_id"] == env_id
        assert policy.identity["observation_space"]["type"] == "Dict"
        raw = torch.load(SHIPPED / f"{algo}-{env_id[4:-3]}.pt", weights_only=True)
        assert any(t.dtype == torch.float16 for t in raw["tensors"].values())  # still compact
    for path in sorted(SHIPPED_MODELS.glob("*.pt")):
        model = ControlAffineODE.load(path)
        assert model.spaces is not None and path.name.startswith(model.env_id[4:])


# ------------------------------------------------------------------ damaged and crafted files
def test_a_policy_file_with_two_flipped_bytes_is_refused(pick_bc: Path) -> None:
    raw = torch.load(pick_bc, weights_only=True)
    weight = raw["tensors"]["net.2.weight"]  # 256 x 256 float16, stored as it is
    _flip_two_bytes(pick_bc, weight.view(torch.uint8).numpy().tobytes()[:64])
    with pytest.raises(ValueError, match="checksum mismatch") as exc:
        load_policy(pick_bc)
    assert str(pick_bc) in str(exc.value)


def test_an_edited_policy_header_is_refused(pick_bc: Path) -> None:
    data = pick_bc.read_bytes()
    assert data.count(b'"seed": 0') == 1
    pick_bc.write_bytes(data.replace(b'"seed": 0', b'"seed": 1'))  # valid JSON, another file
    with pytest.raises(ValueError, match="checksum mismatch") as exc:
        read_policy_file(pick_bc)
    assert str(pick_bc) in str(exc.value)


def test_a_dynamics_checkpoint_with_two_flipped_bytes_is_refused(tmp_path: Path) -> None:
    path = _model(tmp_path)
    weight = torch.load(path, weights_only=True)["tensors"]["net.0.weight"]
    _flip_two_bytes(path, weight.numpy().tobytes()[:64], at=40)
    with pytest.raises(ValueError, match="checksum mismatch") as exc:
        ControlAffineODE.load(path)
    assert str(path) in str(exc.value)


def test_non_finite_weights_are_refused_even_with_a_valid_checksum(pick_bc: Path) -> None:
    meta, tensors = read_policy_file(pick_bc)
    tensors["net.0.bias"] = tensors["net.0.bias"].clone()
    tensors["net.0.bias"][3] = float("nan")
    write_policy_file(pick_bc, "bc", meta, tensors)  # a fresh, valid checksum
    with pytest.raises(ValueError, match="tensor 'net.0.bias' holds NaN or inf") as exc:
        load_policy(pick_bc)
    assert str(pick_bc) in str(exc.value)


def _sealed_checkpoint(src: Path, dst: Path, change: Any) -> Path:
    """``src`` with its metadata edited by ``change`` and sealed again (a valid checksum): the
    checks behind the checksum must refuse it."""
    payload = torch.load(src, weights_only=True)
    meta = json.loads(payload["metadata_json"])
    change(meta)
    payload["metadata_json"] = json.dumps(with_checksum(meta, payload["tensors"]))
    torch.save(payload, dst)
    return dst


@pytest.mark.parametrize(("change", "match"), [
    (lambda m: m["bounds"].update(e_sdot=[float("nan")] * 3), "bounds are not valid.*e_sdot"),
    (lambda m: m["bounds"].update(e_s=[-0.001] * 3), "bounds are not valid.*e_s must be"),
    (lambda m: m["bounds"].update(e_sdot=[0.01, 0.01], e_s=[0.001, 0.001]),
     "bounds e_sdot have 2 entries, the model's state 3"),
    (lambda m: m.update(state_indices=[0, 1, 13]), r"state_indices entries must be in \[0, 12\]"),
    (lambda m: m.update(state_indices=[0, 1, 2.5]), "state_indices must hold integer"),
    (lambda m: m.update(action_indices=[0, 1, 5]), r"action_indices entries must be in \[0, 4\]"),
    (lambda m: m.update(control_dt=-0.1), "control_dt must be in"),
    (lambda m: m.update(format_version=1), "version-1 dynamics checkpoint.*upgrade-files"),
])
def test_dynamics_load_refuses_bad_metadata(tmp_path: Path, change: Any, match: str) -> None:
    path = _sealed_checkpoint(_model(tmp_path), tmp_path / "bad.pt", change)
    with pytest.raises(ValueError, match=match) as exc:
        ControlAffineODE.load(path)
    assert str(path) in str(exc.value)


# ------------------------------------------------------------------ a policy on another task
def test_a_policy_is_refused_on_another_task(pick_bc: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(ValueError, match="made for 'SSP/NeedlePick-v0', not "
                       "'SSP/GauzeRetrieve-v0'.*allow_other_task=True"):
        load_policy(pick_bc, env="SSP/GauzeRetrieve-v0")
    assert load_policy(pick_bc, env="SSP/GauzeRetrieve-v0", allow_other_task=True) is not None
    assert load_policy(pick_bc, env="SSP/SafeNeedlePick-v0") is not None  # the same task
    import gymnasium as gym

    reach = gym.make("SSP/NeedleReach-v0")  # other observations: refused even when allowed
    with pytest.raises(ValueError, match="observation space .*observation: Box\\(15,\\)"):
        load_policy(pick_bc, env=reach, allow_other_task=True)
    reach.close()
    argv = ["evaluate", "--policy", str(pick_bc), "--env", "SSP/GauzeRetrieve-v0",
            "--episodes", "1"]
    line = _fails(argv, capsys)
    assert str(pick_bc) in line and "--allow-other-task" in line
    assert main([*argv, "--allow-other-task", "--json"]) == 0


def test_a_version_1_policy_is_refused_and_upgraded_with_its_tensors_unchanged(
        pick_bc: Path, tmp_path: Path) -> None:
    raw = torch.load(pick_bc, weights_only=True)
    meta = json.loads(raw["meta"])
    old = {k: v for k, v in meta.items() if k not in ("identity", "checksum")}
    old["version"] = 1
    v1 = tmp_path / "bc-NeedlePick.pt"
    torch.save({"meta": json.dumps(old), "tensors": raw["tensors"]}, v1)
    with pytest.raises(ValueError, match="version-1 policy file.*ssp-gym upgrade-files"):
        load_policy(v1)
    assert main(["upgrade-files", str(v1), "--in-place"]) == 0  # env from the file name
    upgraded = torch.load(v1, weights_only=True)
    assert content_digest({}, upgraded["tensors"]) == content_digest({}, raw["tensors"])
    assert load_policy(v1).identity["env_id"] == "SSP/NeedlePick-v0"


# ------------------------------------------------------------------ writers
def _clf_run(out: Path, env_id: str = "SSP/NeedleReach-v0") -> list[str]:
    return ["train", "--algo", "clf", "--env", env_id, "--out", str(out), "--eval-every",
            "0", "--final-episodes", "0", "--no-progress"]


def test_train_over_another_run_is_refused_and_a_failed_overwrite_keeps_it(
        tmp_path: Path, capsys: pytest.CaptureFixture[str],
        monkeypatch: pytest.MonkeyPatch) -> None:
    run = tmp_path / "RUN"
    assert main(_clf_run(run)) == 0
    before = _tree(run)
    line = _fails(_clf_run(run, "SSP/NeedlePick-v0"), capsys)
    assert f"out {run} already holds a finished training (clf on SSP/NeedleReach-v0)" in line
    assert "--overwrite" in line and _tree(run) == before
    # an overwrite that fails half-way (here its final evaluation) leaves the old run
    import ssp_gym.policies.training as training

    def boom(*args: Any, **kwargs: Any) -> Any:
        raise RuntimeError("cut off")

    monkeypatch.setattr(training, "evaluate_policy", boom)
    with pytest.raises(RuntimeError, match="cut off"):
        training.train_policy("clf", "SSP/NeedlePick-v0", out=run, eval_every=0,
                              final_episodes=1, progress=False, overwrite=True)
    assert _tree(run) == before
    monkeypatch.undo()
    assert main([*_clf_run(run, "SSP/NeedlePick-v0"), "--overwrite"]) == 0
    assert load_policy(run / "policy.pt").identity["env_id"] == "SSP/NeedlePick-v0"
    assert not list(tmp_path.glob(".RUN*"))  # no staging folder left behind


def test_train_dynamics_refuses_an_existing_checkpoint_before_reading_data(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = _model(tmp_path)
    before = out.read_bytes()
    line = _fails(["train-dynamics", "--dataset", "ssp/NeedleReach/expert-v0", "--root",
                   str(tmp_path / "no-such-root"), "--out", str(out)], capsys)
    assert f"--out {out} already exists; pass --overwrite" in line
    assert out.read_bytes() == before


def test_export_refuses_an_existing_or_unwritable_zip(
        pick_bc: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    zipped = tmp_path / "model.zip"
    zipped.write_bytes(b"an earlier export")
    line = _fails(["export", "--policy", str(pick_bc), "--out", str(zipped)], capsys)
    assert f"--out {zipped} already exists" in line and zipped.read_bytes() == b"an earlier export"
    line = _fails(["export", "--policy", str(pick_bc), "--out", "/proc/ssp-gym/model.zip"],
                  capsys)
    assert "--out /proc/ssp-gym/model.zip: cannot create files in /proc" in line
    line = _fails(["export", "--policy", str(pick_bc), "--out", str(pick_bc / "model.zip")],
                  capsys)
    assert f"{pick_bc} is a file, not a folder" in line


def test_make_pretrained_refuses_existing_models_before_collecting(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "models"
    out.mkdir()
    shutil.copy(SHIPPED_MODELS / "NeedleReach-v0.pt", out)
    before = _tree(out)
    line = _fails(["make-pretrained", "dynamics", "--tasks", "SSP/NeedleReach-v0", "--out-dir",
                   str(out), "--root", str(tmp_path / "demos"), "--no-progress"], capsys)
    assert f"--out-dir {out} already holds NeedleReach-v0.pt" in line and "--overwrite" in line
    assert _tree(out) == before and not (tmp_path / "demos").exists()


def test_render_docs_and_demo_refuse_existing_pictures(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    docs = tmp_path / "images"
    docs.mkdir()
    (docs / "needle_pick.png").write_bytes(b"the README's picture")
    before = _tree(docs)
    line = _fails(["dev", "render-docs", "--out-dir", str(docs)], capsys)
    assert str(docs / "needle_pick.png") in line and "--overwrite" in line
    assert _tree(docs) == before  # no picture rendered before the refusal
    picture = tmp_path / "demo.png"
    picture.write_bytes(b"an earlier demo")
    line = _fails(["demo", "--out", str(picture)], capsys)
    assert f"--out {picture} already exists" in line
    video = tmp_path / "demo.gif"
    video.write_bytes(b"an earlier video")
    line = _fails(["demo", "--out", str(tmp_path / "new.png"), "--video", str(video)], capsys)
    assert f"--video {video} already exists" in line
    assert picture.read_bytes() == b"an earlier demo" and video.read_bytes() == b"an earlier video"
    assert not (tmp_path / "new.png").exists()


def test_benchmark_and_stress_refuse_another_profiles_run(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from ssp_gym.benchmark import load_config
    from ssp_gym.benchmark.grid.runner import _check_benchmark_out

    run = tmp_path / "bench"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"name": "full"}))
    (run / "results.md").write_text("the full profile's tables")
    before = _tree(run)
    line = _fails(["benchmark", "--profile", "quick", "--out", str(run)], capsys)
    assert "holds the run of benchmark profile 'full', not 'quick'" in line
    assert _tree(run) == before
    assert _check_benchmark_out(run, load_config("full"), False) == run  # the same: resumed
    assert _check_benchmark_out(run, load_config("quick"), True) == run  # --overwrite
    stress = tmp_path / "stress"
    stress.mkdir()
    (stress / "profile.json").write_text(json.dumps({"name": "full"}))
    before = _tree(stress)
    line = _fails(["stress", "--profile", "quick", "--out", str(stress)], capsys)
    assert "holds a stress run of another profile ('full'" in line
    assert _tree(stress) == before
    other = tmp_path / "notes"
    other.mkdir()
    (other / "todo.txt").write_text("mine")
    line = _fails(["benchmark", "--profile", "quick", "--out", str(other)], capsys)
    assert "holds files that are no benchmark run" in line


def test_upgrade_files_refuses_to_replace_without_asking(
        pick_bc: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "up"
    out.mkdir()
    (out / "policy.pt").write_bytes(b"mine")
    line = _fails(["upgrade-files", str(pick_bc), "--env", "SSP/NeedlePick-v0", "--out-dir",
                   str(out)], capsys)
    assert f"{out / 'policy.pt'} already exists" in line
    assert (out / "policy.pt").read_bytes() == b"mine"


def test_a_failed_write_leaves_the_old_file_and_no_temporary(
        pick_bc: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    before = pick_bc.read_bytes()
    meta, tensors = read_policy_file(pick_bc)

    def broken_save(obj: Any, f: Any, *args: Any, **kwargs: Any) -> None:
        Path(f).write_bytes(b"half a file")
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", broken_save)
    with pytest.raises(OSError, match="disk full"):
        write_policy_file(pick_bc, "bc", meta, tensors)
    assert pick_bc.read_bytes() == before
    assert sorted(p.name for p in pick_bc.parent.iterdir()) == [pick_bc.name]
