"""Pretrained policies: compact files, ``load_pretrained``, ``make-pretrained policies`` and
``evaluate --pretrained``, on tiny policies trained here (and the shipped ones when present)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import ssp_gym  # noqa: F401
from ssp_gym.artifacts.policies import EVAL_SEED, FOR_SAFETY_LAYER, import_run
from ssp_gym.cli import main
from ssp_gym.file_identity import with_checksum
from ssp_gym.policies import (
    Demonstrations,
    available_pretrained,
    evaluate_policy,
    load_policy,
    load_pretrained,
    save_compact,
    train_policy,
)
from ssp_gym.policies.base import (
    COMPACT_MIN_ELEMENTS,
    compact_policy_file,
    read_policy_file,
    write_policy_file,
)
from ssp_gym.policies.pretrained import ENV_VAR, PRETRAINED_DIR, task_name

ENV_ID = "SSP/NeedleReach-v0"
#: Tiny trainings: a few gradient / env steps each (what is tested is the plumbing).
TINY = {"bc": (20, None), "dp": (10, {"down_dims": [8, 16], "inference_steps": 3}),
        "dex": (120, None)}


@pytest.fixture(scope="session")
def tiny_runs(tmp_path_factory: pytest.TempPathFactory, demo_root: Path,
              reach_demos: Demonstrations) -> dict[str, Path]:
    """``ssp-gym train`` output dirs of a tiny BC, DP and DEX on NeedleReach (2 demos)."""
    del reach_demos  # the 10-episode dataset must exist before a 2-demo training reads it
    base = tmp_path_factory.mktemp("runs")
    runs = {}
    for algo, (steps, kwargs) in TINY.items():
        res = train_policy(algo, ENV_ID, steps=steps, demos=2, out=base / algo, eval_every=0,
                           checkpoint_every=0, final_episodes=0, demo_root=demo_root,
                           progress=False, algo_kwargs=kwargs)
        runs[algo] = res.out
    return runs


@pytest.fixture(scope="session")
def tiny_root(tmp_path_factory: pytest.TempPathFactory, tiny_runs: dict[str, Path]) -> Path:
    """A pretrained folder holding the three tiny runs, imported with one evaluation episode."""
    root = tmp_path_factory.mktemp("pretrained")
    for algo, run in tiny_runs.items():
        import_run(run, algo, ENV_ID, out_dir=root, episodes=1, log=lambda _: None)
    return root


def _observations(n: int = 6) -> list[dict[str, np.ndarray]]:
    env = gym.make(ENV_ID)
    out = []
    obs, _ = env.reset(seed=5)
    env.action_space.seed(5)  # the same observations on every run
    for _ in range(n):
        out.append(obs)
        obs, *_ = env.step(env.action_space.sample())
    env.close()
    return out


# ------------------------------------------------------------------------- compact storage
@pytest.mark.parametrize("algo", ["bc", "dex", "dp"])
def test_compact_round_trip(algo: str, tiny_runs: dict[str, Path], tmp_path: Path) -> None:
    full = tiny_runs[algo] / "policy.pt"
    policy = load_policy(full, algo)
    compact = save_compact(policy, tmp_path / f"{algo}.pt")
    ratio = compact.stat().st_size / full.stat().st_size
    assert 0.4 < ratio < 0.65, ratio  # float16 weights: about half the file
    raw = torch.load(compact, weights_only=True)
    halves = [k for k, v in raw["tensors"].items() if v.dtype == torch.float16]
    assert halves and all(raw["tensors"][k].numel() >= COMPACT_MIN_ELEMENTS for k in halves)
    assert set(halves) == set(json.loads(raw["meta"])["compact"]["tensors"])
    _, tensors = read_policy_file(compact)  # read back in the original dtypes
    _, originals = read_policy_file(full)
    assert {k: v.dtype for k, v in tensors.items()} == {k: v.dtype for k, v in originals.items()}
    small = [k for k, v in originals.items() if v.is_floating_point() and k not in halves]
    assert small and all(torch.equal(tensors[k], originals[k]) for k in small)
    loaded = load_policy(compact, algo)
    if algo == "dp":
        # the denoiser's noise prediction differs by float16 rounding; the sampled actions are
        # not compared: 10 denoising steps of this barely trained network amplify that rounding
        # by an amount that depends on the observation (the shipped DPs score the same in
        # float16 and float32: their summary.json)
        gen = torch.Generator().manual_seed(0)
        a_k = torch.randn((4, policy.horizon, policy.action_dim), generator=gen)
        cond = torch.randn((4, policy.n_obs * policy.state_dim), generator=gen)
        for k in (0, 50, 99):
            steps = torch.full((4,), k, dtype=torch.long)
            with torch.no_grad():
                eps, eps16 = policy.net(a_k, steps, cond), loaded.net(a_k, steps, cond)
            assert (eps - eps16).abs().max() < 5e-3 * max(1.0, eps.abs().max().item())
    else:
        for obs in _observations():
            a = policy.predict(obs, episode_start=np.array([True]))[0]
            b = loaded.predict(obs, episode_start=np.array([True]))[0]
            assert np.abs(a - b).max() < 5e-3  # float16 rounding: about 1e-4
    # compacting again is lossless: the float16 values are stored unchanged
    again = compact_policy_file(compact, tmp_path / "again.pt")
    _, twice = read_policy_file(again)
    assert all(torch.equal(twice[k], tensors[k]) for k in tensors)


def test_compact_keeps_out_of_range_tensors(tmp_path: Path) -> None:
    big = torch.full((COMPACT_MIN_ELEMENTS,), 1e5)
    path = write_policy_file(tmp_path / "x.pt", "bc", {}, {"big": big,
                                                           "w": torch.ones(COMPACT_MIN_ELEMENTS)},
                             half_precision=True)
    raw = torch.load(path, weights_only=True)
    assert raw["tensors"]["big"].dtype == torch.float32  # 1e5 does not fit float16
    assert raw["tensors"]["w"].dtype == torch.float16
    assert not path.with_name("x.pt.partial").exists()


def test_corrupted_compact_header(tiny_runs: dict[str, Path], tmp_path: Path) -> None:
    compact = compact_policy_file(tiny_runs["bc"] / "policy.pt", tmp_path / "bc.pt")
    raw = torch.load(compact, weights_only=True)
    meta = json.loads(raw["meta"])
    meta["compact"]["tensors"]["net.missing"] = "float32"
    meta = with_checksum(meta, raw["tensors"])  # sealed again: the header check must hold
    torch.save({"meta": json.dumps(meta), "tensors": raw["tensors"]}, compact)
    with pytest.raises(ValueError, match="compact-storage header lists 'net.missing'"):
        read_policy_file(compact)


# ------------------------------------------------------------------ import and summary.json
def test_import_run_writes_files_and_summary(tiny_root: Path, tiny_runs: dict[str, Path]) -> None:
    summary = json.loads((tiny_root / "summary.json").read_text())
    entries = summary["policies"]
    assert set(entries) == {"bc-NeedleReach", "dp-NeedleReach", "dex-NeedleReach"}
    bc = entries["bc-NeedleReach"]
    assert bc["train_command"] == ("ssp-gym train --algo bc --env SSP/NeedleReach-v0 "
                                   "--steps 20 --demos 2 --seed 0")
    assert entries["dp-NeedleReach"]["train_command"].endswith(
        "--seed 0 --down-dims 8,16 --inference-steps 3")
    assert bc["command"].startswith("ssp-gym make-pretrained --policies --import-run ")
    for key, entry in entries.items():
        algo = key.split("-")[0]
        assert (tiny_root / entry["file"]).stat().st_size == entry["bytes"]
        assert entry["bytes"] < 0.65 * entry["bytes_float32"]
        assert entry["bytes_float32"] == (tiny_runs[algo] / "policy.pt").stat().st_size
        assert entry["steps"] == TINY[algo][0] and entry["seed"] == 0
        assert entry["eval_episodes"] == 1 and entry["eval_seed"] == EVAL_SEED
        zones = {f"ssp-{z}{s}" for z in ("cylinder", "sphere") for s in ("", FOR_SAFETY_LAYER)
                 } if algo in ("dex", "dp") else set()
        assert set(entry["evaluation"]) == {"bare", "bare-float32"} | zones
        if algo == "dex":  # for_safety_layer leaves DEX as it is: the same episodes, once
            ev = entry["evaluation"]
            assert ev["ssp-cylinder"] == ev["ssp-cylinder" + FOR_SAFETY_LAYER]
        for setting, res in entry["evaluation"].items():
            assert res["episodes"] == 1
            if setting.startswith("ssp-"):
                assert res["min_safe_margin"] is not None  # a zone was there
            else:
                assert res["min_safe_margin"] is None  # no zone: inf, written as null


def test_import_run_refuses_mismatched_runs(tiny_runs: dict[str, Path], tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="is a 'bc' run on 'SSP/NeedleReach-v0', not 'dp'"):
        import_run(tiny_runs["bc"], "dp", "NeedleReach", out_dir=tmp_path, episodes=1)
    with pytest.raises(ValueError, match="not 'bc' on 'SSP/NeedlePick-v0'"):
        import_run(tiny_runs["bc"], "bc", "NeedlePick", out_dir=tmp_path, episodes=1)
    with pytest.raises(ValueError, match="has no policy.pt"):
        import_run(tmp_path, "bc", "NeedleReach", out_dir=tmp_path, episodes=1)


# --------------------------------------------------------------------------- load_pretrained
def test_available_and_load(tiny_root: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (tiny_root / "notes.pt").write_bytes(b"")  # not <algo>-<Task>.pt: ignored
    want = [("bc", ENV_ID), ("dex", ENV_ID), ("dp", ENV_ID)]
    assert available_pretrained(tiny_root) == want
    obs = _observations(1)[0]
    for algo, env_id in want:
        for name in (env_id, "NeedleReach", "NeedleReach-v0"):
            policy = load_pretrained(algo.upper() if name == "NeedleReach" else algo, name,
                                     root=tiny_root)
            action, _ = policy.predict(obs)
            assert action.shape == (5,) and np.all(np.abs(action) <= 1.0)
    monkeypatch.setenv(ENV_VAR, str(tiny_root))
    assert available_pretrained() == want
    assert load_pretrained("bc", ENV_ID).predict(obs)[0].shape == (5,)
    monkeypatch.setenv(ENV_VAR, str(tiny_root / "nowhere"))
    assert available_pretrained() == []


def test_unknown_pair_lists_the_available_ones(tiny_root: Path) -> None:
    with pytest.raises(ValueError) as exc:
        load_pretrained("bc", "SSP/PegTransfer-v0", root=tiny_root)
    text = str(exc.value)
    assert "no pretrained 'bc' policy for 'PegTransfer'" in text
    assert "bc NeedleReach, dex NeedleReach, dp NeedleReach" in text
    assert "ssp-gym make-pretrained policies --algos bc --tasks PegTransfer" in text
    with pytest.raises(ValueError, match="available .* pairs: none"):
        load_pretrained("dex", ENV_ID, root=tiny_root / "empty")
    with pytest.raises(ValueError, match="not an SSP task"):
        load_pretrained("dex", "SSP/NoSuchTask-v0", root=tiny_root)
    with pytest.raises(ValueError, match="algo must be"):
        load_pretrained("", ENV_ID, root=tiny_root)
    assert task_name("SSP/GauzeRetrieve-v0") == task_name("GauzeRetrieve") == "GauzeRetrieve"
    assert task_name("SSP/SafeGauzeRetrieve-v0") == "GauzeRetrieve"  # the filtered variant


def _copy_root(tiny_root: Path, tmp_path: Path) -> Path:
    root = tmp_path / "pretrained"
    shutil.copytree(tiny_root, root)
    return root


def test_broken_files_say_how_to_regenerate(tiny_root: Path, tmp_path: Path) -> None:
    root = _copy_root(tiny_root, tmp_path)
    redo = f"ssp-gym make-pretrained policies --algos {{}} --tasks NeedleReach --out-dir {root}"
    (root / "bc-NeedleReach.pt").write_bytes(b"\x00 not a policy file" * 20)
    with pytest.raises(ValueError, match="not a readable") as exc:
        load_pretrained("bc", ENV_ID, root=root)
    assert redo.format("bc") in str(exc.value)
    # a diffusion policy of another design (its dp_format)
    meta, tensors = read_policy_file(root / "dp-NeedleReach.pt")
    meta["dp_format"] = -1
    rest = {k: v for k, v in meta.items() if k not in ("format", "version", "algo")}
    write_policy_file(root / "dp-NeedleReach.pt", "dp", rest, tensors)
    with pytest.raises(ValueError, match="earlier ssp-gym design") as exc:
        load_pretrained("dp", ENV_ID, root=root)
    assert redo.format("dp") in str(exc.value)
    # tensors that do not fit the declared layers
    meta, tensors = read_policy_file(root / "dex-NeedleReach.pt")
    key = next(k for k in tensors if k.startswith("actor.mu.0.weight"))
    tensors[key] = tensors[key][:-1]
    rest = {k: v for k, v in meta.items() if k not in ("format", "version", "algo")}
    write_policy_file(root / "dex-NeedleReach.pt", "dex", rest, tensors)
    with pytest.raises(ValueError, match="does not load with this ssp-gym") as exc:
        load_pretrained("dex", ENV_ID, root=root)
    assert redo.format("dex") in str(exc.value)


def test_a_file_for_other_observations_is_refused(tiny_root: Path, tmp_path: Path) -> None:
    root = _copy_root(tiny_root, tmp_path)
    shutil.copy(root / "bc-NeedleReach.pt", root / "bc-PegTransfer.pt")
    # the file records its task (its identity), which is checked before its spaces
    with pytest.raises(ValueError, match="made for 'SSP/NeedleReach-v0', not "
                       "'SSP/PegTransfer-v0'") as exc:
        load_pretrained("bc", "PegTransfer", root=root)
    assert "--algos bc --tasks PegTransfer" in str(exc.value)
    shutil.copy(root / "dp-NeedleReach.pt", root / "bc-NeedleReach.pt")
    with pytest.raises(ValueError, match="holds a 'dp' policy, not 'bc'"):
        load_pretrained("bc", ENV_ID, root=root)


# -------------------------------------------------------------------------- command lines
def test_evaluate_pretrained_cli(tiny_root: Path, monkeypatch: pytest.MonkeyPatch,
                                 capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setenv(ENV_VAR, str(tiny_root))
    rc = main(["evaluate", "--pretrained", "dex", "--env", ENV_ID, "--nogo", "cylinder",
               "--safety", "--episodes", "1", "--json"])
    assert rc == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["episodes"] == 1 and res["min_safe_margin"] is not None
    # the same numbers as evaluating the file itself
    from ssp_gym.policies import make_env

    env = make_env(ENV_ID, "cylinder", True)
    direct = evaluate_policy(load_policy(tiny_root / "dex-NeedleReach.pt"), env, 1,
                             seed=10_000).as_dict()
    env.close()
    assert res["success"] == direct["success"]
    assert res["min_safe_margin"] == pytest.approx(direct["min_safe_margin"])
    assert main(["evaluate", "--pretrained", "dp", "--algo", "dex", "--env", ENV_ID]) == 2
    assert "contradicts --pretrained" in capsys.readouterr().err
    assert main(["evaluate", "--pretrained", "bc", "--env", "SSP/PegTransfer-v0"]) == 2
    assert "bc NeedleReach" in capsys.readouterr().err
    for argv in (["--policy", "x.pt", "--pretrained", "bc"], []):
        with pytest.raises(SystemExit) as exc:
            main(["evaluate", "--env", ENV_ID, *argv])
        assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "not allowed with argument" in err and "one of the arguments" in err


def test_reevaluate_trains_nothing_and_records_both_filtered_settings(
        tiny_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = tmp_path / "pretrained"
    shutil.copytree(tiny_root, root)
    before = json.loads((root / "summary.json").read_text())["policies"]
    files = {p.name: p.read_bytes() for p in root.glob("*.pt")}
    argv = ["make-pretrained", "policies", "--reevaluate", "--algos", "dp", "bc", "--tasks",
            "NeedleReach", "--eval-episodes", "2", "--out-dir", str(root)]
    assert main(argv) == 0
    assert "dp-NeedleReach: re-evaluated" in capsys.readouterr().out
    assert {p.name: p.read_bytes() for p in root.glob("*.pt")} == files  # nothing retrained
    after = json.loads((root / "summary.json").read_text())["policies"]
    dp = after["dp-NeedleReach"]
    assert dp["eval_episodes"] == 2 and dp["evaluation"]["bare"]["episodes"] == 2
    for zone in ("cylinder", "sphere"):
        assert dp["evaluation"][f"ssp-{zone}"]["episodes"] == 2
        assert dp["evaluation"][f"ssp-{zone}{FOR_SAFETY_LAYER}"]["episodes"] == 2
    # the full-precision evaluation cannot be redone from the folder: kept, and said so
    assert dp["evaluation"]["bare-float32"] == before["dp-NeedleReach"]["evaluation"][
        "bare-float32"]
    assert dp["reevaluation"]["kept"] == ["bare-float32"]
    assert dp["reevaluation"]["command"].startswith(
        "ssp-gym make-pretrained --policies --reevaluate --algos dp --tasks NeedleReach")
    assert dp["command"] == before["dp-NeedleReach"]["command"]  # how it was made
    assert after["dex-NeedleReach"] == before["dex-NeedleReach"]  # not asked for
    assert "(" in summary_table_line(root, "dp")  # both figures in the table
    assert main([*argv[:4], "dex", "--tasks", "PegTransfer", "--out-dir", str(root)]) == 2
    assert "--algos dex --tasks PegTransfer" in capsys.readouterr().err
    assert main([*argv, "--force"]) == 2
    assert "do not apply to --reevaluate" in capsys.readouterr().err


def summary_table_line(root: Path, algo: str) -> str:
    from ssp_gym.artifacts.policies import summary_table

    return next(ln for ln in summary_table(root).splitlines() if ln.startswith(f"| {algo} |"))


def test_make_pretrained_policies_cli(demo_root: Path, tiny_runs: dict[str, Path],
                                      tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out, runs = tmp_path / "out", tmp_path / "runs"
    argv = ["make-pretrained", "policies", "--algos", "bc", "--tasks", "NeedleReach",
            "--steps-bc", "10", "--demos", "2", "--eval-episodes", "1", "--out-dir", str(out),
            "--runs-dir", str(runs), "--root", str(demo_root), "--no-progress"]
    assert main(argv) == 0
    entry = json.loads((out / "summary.json").read_text())["policies"]["bc-NeedleReach"]
    assert entry["steps"] == 10 and (runs / "bc-NeedleReach" / "policy.pt").is_file()
    assert entry["command"] == (
        "ssp-gym make-pretrained --policies --algos bc --tasks NeedleReach --steps-bc 10 "
        f"--seed 0 --demos 2 --eval-episodes 1 --out-dir {out}")
    assert load_pretrained("bc", "NeedleReach", root=out).predict(_observations(1)[0])[0].shape \
        == (5,)
    stamp = (out / "bc-NeedleReach.pt").stat().st_mtime_ns
    capsys.readouterr()
    assert main(argv) == 0  # resumable: a pair already made is kept
    assert "kept" in capsys.readouterr().out
    assert (out / "bc-NeedleReach.pt").stat().st_mtime_ns == stamp
    # another folder, same runs: the finished training is compacted again, not retrained
    run_stamp = (runs / "bc-NeedleReach" / "policy.pt").stat().st_mtime_ns
    other = ["--out-dir" if a == str(out) else a for a in argv]
    other[other.index("--out-dir") + 1] = str(tmp_path / "other")
    assert main(other) == 0
    assert "reusing the finished training" in capsys.readouterr().out
    assert (runs / "bc-NeedleReach" / "policy.pt").stat().st_mtime_ns == run_stamp
    assert (tmp_path / "other" / "bc-NeedleReach.pt").read_bytes() == \
        (out / "bc-NeedleReach.pt").read_bytes()
    # --force trains again (deterministically: the same weights)
    assert main([*argv, "--force"]) == 0
    assert (runs / "bc-NeedleReach" / "policy.pt").stat().st_mtime_ns != run_stamp
    assert "kept" not in capsys.readouterr().out
    _, before = read_policy_file(tmp_path / "other" / "bc-NeedleReach.pt")
    _, after = read_policy_file(out / "bc-NeedleReach.pt")
    assert all(torch.equal(before[k], after[k]) for k in before)
    # --import-run records a run trained elsewhere next to it
    assert main(["make-pretrained", "policies", "--import-run", str(tiny_runs["dex"]),
                 "--algo", "dex", "--task", ENV_ID, "--eval-episodes", "1", "--out-dir",
                 str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())["policies"]
    assert set(summary) == {"bc-NeedleReach", "dex-NeedleReach"}
    assert summary["dex-NeedleReach"]["train_command"].startswith("ssp-gym train --algo dex")
    assert available_pretrained(out) == [("bc", ENV_ID), ("dex", ENV_ID)]


def test_make_pretrained_dp_gets_recovery_demonstrations(
        demo_root: Path, reach_demos: Demonstrations, tmp_path: Path,
        monkeypatch: pytest.MonkeyPatch) -> None:
    """The DP trains with its task's default recovery episodes, its command says so, and a
    finished run with another count is not reused."""
    del reach_demos  # the 10-episode dataset must exist before a 2-demo training reads it
    import ssp_gym.artifacts.policies as mp
    from ssp_gym.artifacts.policies import _finished_run
    from ssp_gym.policies.demos import DP_RECOVERY_DEMOS, default_recovery

    assert default_recovery("dp", "SSP/NeedlePick-v0") == 100
    assert default_recovery("dp", "SSP/PegTransfer-v0") == 0
    assert default_recovery("dex", "SSP/NeedlePick-v0") == 0
    with pytest.raises(ValueError, match="recovery_demos"):
        mp.make_pretrained_policies(["dp"], ["NeedleReach"], tmp_path, recovery_demos={"dex": 3})
    monkeypatch.setitem(DP_RECOVERY_DEMOS, "NeedleReach", 1)  # one episode keeps it fast
    out, runs = tmp_path / "out", tmp_path / "runs"
    mp.make_pretrained_policies(["dp"], ["NeedleReach"], out, steps={"dp": 5}, demos=2,
                                runs_dir=runs, episodes=1, demo_root=demo_root,
                                progress=False, log=lambda _: None)
    entry = json.loads((out / "summary.json").read_text())["policies"]["dp-NeedleReach"]
    assert "--eval-episodes 1 --recovery-demos 1" in entry["command"]
    assert entry["train_settings"]["recovery_demos"] == 1
    assert "--recovery-demos 1" in entry["train_command"]
    run = runs / "dp-NeedleReach"
    assert _finished_run(run, "dp", "NeedleReach", 5, 0, 2, 1)
    assert not _finished_run(run, "dp", "NeedleReach", 5, 0, 2, 0)


def test_make_pretrained_dynamics_makes_every_tasks_models(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import ssp_gym.artifacts.dynamics as dynamics

    calls = []
    monkeypatch.setattr(dynamics, "make_pretrained",
                        lambda tasks, out_dir, **kw: calls.append((tasks, out_dir, kw)))
    assert main(["make-pretrained", "dynamics", "--out-dir", str(tmp_path), "--epochs", "3"]) == 0
    tasks, out_dir, kw = calls[0]
    assert tasks == ["SSP/NeedleReach-v0", "SSP/NeedlePick-v0", "SSP/GauzeRetrieve-v0",
                     "SSP/PegTransfer-v0", "SSP/PathFollow-v0"]
    assert out_dir == tmp_path and kw["epochs"] == 3
    assert kw["calibration_episodes"] == 1000 and kw["policy_calibration_episodes"] == 40


def test_make_pretrained_old_spellings_still_run_with_a_warning(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    """``make-pretrained --policies ...`` and ``make-pretrained --flag ...`` (the dynamics
    models) are deprecated for one release: they run the new subcommands and say so."""
    import ssp_gym.artifacts.dynamics as dynamics

    calls = []
    monkeypatch.setattr(dynamics, "make_pretrained",
                        lambda tasks, out_dir, **kw: calls.append((tasks, out_dir, kw)))
    assert main(["make-pretrained", "--out-dir", str(tmp_path), "--epochs", "3"]) == 0
    assert calls[0][1] == tmp_path and calls[0][2]["epochs"] == 3
    assert "use `ssp-gym make-pretrained dynamics ...`" in capsys.readouterr().err
    entry = {"algo": "bc", "env_id": "SSP/NeedlePick-v0", "steps": 4000, "bytes": 150_000,
             "evaluation": {"bare": {"success": 0.9}}}
    (tmp_path / "summary.json").write_text(json.dumps({"policies": {"bc-NeedlePick": entry}}))
    assert main(["make-pretrained", "--policies", "--table", "--out-dir", str(tmp_path)]) == 0
    out, err = capsys.readouterr()
    assert "| bc | NeedlePick |" in out
    assert "use `ssp-gym make-pretrained policies ...`" in err


def _status(argv: list[str]) -> int | str | None:
    """``main(argv)``'s exit status, argparse's own errors (a ``SystemExit``) included."""
    try:
        return main(argv)
    except SystemExit as exc:
        return exc.code


@pytest.mark.parametrize("argv, message", [
    (["policies", "--epochs", "3"], "unrecognized arguments: --epochs 3"),
    (["dynamics", "--algos", "bc"], "unrecognized arguments: --algos bc"),
    (["dynamics", "--recovery-demos", "0"], "unrecognized arguments: --recovery-demos 0"),
    (["dynamics", "--tf32"], "unrecognized arguments: --tf32"),
    (["policies", "--import-run", "x"], "--import-run needs --algo and --task"),
    (["policies", "--import-run", "x", "--algo", "bc", "--task", "NeedleReach", "--force"],
     "--force do not apply to --import-run"),
    (["policies", "--import-run", "x", "--algo", "bc", "--task", "NeedleReach", "--seed", "3"],
     "--seed do not apply to --import-run"),
    (["policies", "--algo", "bc"], "--algo and --task go with --import-run"),
    (["policies", "--tasks", "Nope"], "not an SSP task"),
    (["policies", "--import-run", "x", "--algo", "bc", "--task", "NeedleReach",
      "--recovery-demos", "5"], "--recovery-demos do not apply to --import-run"),
])
def test_make_pretrained_bad_arguments(argv: list[str], message: str, tmp_path: Path,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    assert _status(["make-pretrained", *argv, "--out-dir", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert message in err and err.startswith(f"ssp-gym make-pretrained {argv[0]}: error: ")


# ------------------------------------------------------------------- the shipped policies
_SHIPPED = available_pretrained(PRETRAINED_DIR)


@pytest.mark.slow
@pytest.mark.skipif(not _SHIPPED, reason="no policies shipped in ssp_gym/policies/pretrained "
                    "(ssp-gym make-pretrained policies makes them)")
@pytest.mark.parametrize("algo, env_id", _SHIPPED or [("none", "none")])
def test_shipped_policy_succeeds(algo: str, env_id: str) -> None:
    """The first 3 of the 20 recorded held-out episodes: a policy recorded at >= 0.9 succeeds
    in 2 of them, one recorded lower in at least 1; one recorded below 0.5 is a known failure
    (summary.json says so, the README too) and is expected to fail here."""
    recorded = json.loads((PRETRAINED_DIR / "summary.json").read_text())["policies"][
        f"{algo}-{env_id.split('/')[-1].removesuffix('-v0')}"]["evaluation"]["bare"]["success"]
    policy = load_pretrained(algo, env_id, root=PRETRAINED_DIR)
    env = gym.make(env_id)
    try:
        res = evaluate_policy(policy, env, 3, seed=EVAL_SEED)
    finally:
        env.close()
    if recorded < 0.5:
        assert res.success < 1.0, f"{algo} on {env_id} is recorded failing but succeeds now"
        pytest.xfail(f"{algo} on {env_id}: recorded bare success {recorded:.2f} in summary.json")
    need = 2 / 3 if recorded >= 0.9 else 1 / 3
    assert res.success >= need, (f"{algo} on {env_id}: success {res.success:.2f} on 3 episodes "
                                 f"(recorded {recorded:.2f} on 20)")


def test_readme_example_runs(tiny_root: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    readme = (Path(__file__).parents[2] / "README.md").read_text()
    section = readme[readme.index("### Pretrained policies"):]
    code = section[section.index("```python") + len("```python"):]
    code = code[: code.index("```")]
    # the shipped policy used as loaded: no wrapper around it
    assert "policy = load_pretrained(\"dp\", \"SSP/NeedlePick-v0\")" in code
    monkeypatch.setenv(ENV_VAR, str(tiny_root))  # the tiny DEX, on the task it was trained on
    namespace: dict[str, object] = {}
    exec(code.replace("NeedlePick", "NeedleReach").replace("range(100)", "range(5)"), namespace)
    assert "safety" in namespace["info"]


def test_train_command_of_dex_updates_per_episode() -> None:
    from ssp_gym.policies.train_options import train_command

    cmd = train_command({"algo": "dex", "env_id": "SSP/PegTransfer-v0", "steps": 100000,
                         "seed": 0, "algo_kwargs": {"updates_per_episode": 100.0,
                                                    "expert_neighbours": "all"}})
    assert cmd == ("ssp-gym train --algo dex --env SSP/PegTransfer-v0 --steps 100000 --seed 0 "
                   "--expert-neighbours all --updates-per-episode 100.0")
    with pytest.raises(ValueError, match="no ssp-gym train option"):
        train_command({"algo": "dex", "env_id": "SSP/PegTransfer-v0",
                       "algo_kwargs": {"tau": 0.1}})
    # the message names the options of the run's own algorithm
    with pytest.raises(ValueError, match=r"\['n_steps'\].*--algo ppo sets only "
                       r"\['cost_limit', 'lagrangian_lr'\]"):
        train_command({"algo": "ppo", "env_id": "SSP/NeedleReach-v0",
                       "algo_kwargs": {"cost_limit": 0.0, "n_steps": 512}})
    with pytest.raises(ValueError, match=r"--algo sac sets only \['store_action'\]"):
        train_command({"algo": "sac", "env_id": "SSP/NeedleReach-v0",
                       "algo_kwargs": {"train_freq": 100}})
    assert train_command({"algo": "sac", "env_id": "SSP/NeedleReach-v0", "nogo": "cylinder",
                          "safety": True, "algo_kwargs": {"store_action": "nominal"}}).endswith(
        "--safety --store-action nominal")
    assert main(["train", "--algo", "ppo", "--env", "SSP/NeedleReach-v0",
                 "--store-action", "nominal"]) == 2
    assert train_command({"algo": "ppo", "env_id": "SSP/NeedleReach-v0",
                          "algo_kwargs": {"cost_limit": 0.0}}).endswith("--cost-limit 0.0")
    assert main(["train", "--algo", "bc", "--env", "SSP/NeedleReach-v0",
                 "--updates-per-episode", "10"]) == 2


def test_summary_table(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from ssp_gym.artifacts.policies import summary_table

    with pytest.raises(ValueError, match="records no policies"):
        summary_table(tmp_path)
    ev = {"success": 0.9, "success_no_violation": 0.85, "collision_rate": 0.0}
    entries = {"dex-NeedlePick": {"algo": "dex", "env_id": "SSP/NeedlePick-v0", "steps": 100000,
                                  "bytes": 1_100_000, "evaluation": {
                                      "bare": ev, "ssp-cylinder": ev, "ssp-sphere": ev}},
               "bc-NeedlePick": {"algo": "bc", "env_id": "SSP/NeedlePick-v0", "steps": 4000,
                                 "bytes": 150_000, "evaluation": {"bare": ev}}}
    (tmp_path / "summary.json").write_text(json.dumps({"policies": entries}))
    lines = summary_table(tmp_path).splitlines()
    assert lines[2] == ("| dex | NeedlePick | 100,000 | 1.10 MB | 0.90 | 0.85 / 0.00 | "
                        "0.85 / 0.00 |")
    assert lines[3] == "| bc | NeedlePick | 4,000 | 0.15 MB | 0.90 | - | - |"
    assert lines[-1] == "2 files, 1.2 MB in all."
    assert main(["make-pretrained", "policies", "--table", "--out-dir", str(tmp_path)]) == 0
    assert "| dex | NeedlePick |" in capsys.readouterr().out
