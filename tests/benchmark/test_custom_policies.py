"""Your own agent in the benchmark: ``[custom_policies]`` (an SB3 zip trained outside ssp-gym, a
factory returning a plain callable), ``--policy NAME=SPEC``, ``evaluate_agents`` with a live
object, content-hash cache keys and one-line errors naming the key."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from ssp_gym.benchmark import BenchmarkConfig, evaluate_agents, load_config, run_benchmark
from ssp_gym.benchmark.grid.agents import (
    AgentAdapter,
    agent_spec,
    custom_specs,
    with_custom_policies,
)
from ssp_gym.benchmark.grid.report import method_name, parse_main_table
from ssp_gym.cli import main

STRAIGHT = "bench_user_agents:straight_at_goal"  # tests/benchmark/bench_user_agents.py


@pytest.fixture(autouse=True)
def _one_torch_thread():  # noqa: ANN202
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _tiny_sac_zip(path: Path, steps: int = 300, seed: int = 0) -> Any:
    """An SB3 SAC trained with SB3 alone (no ssp-gym policy code) and saved as SB3 does."""
    import gymnasium as gym
    from stable_baselines3 import SAC

    import ssp_gym  # noqa: F401  (registers the env id only)

    env = gym.make("SSP/NeedleReach-v0")
    model = SAC("MultiInputPolicy", env, learning_starts=100, buffer_size=1000, batch_size=32,
                policy_kwargs={"net_arch": [32, 32]}, seed=seed)
    model.learn(steps)
    model.save(path)
    env.close()
    return model


@pytest.mark.parametrize(("name", "spec", "match"), [
    ("dp", STRAIGHT, "clashes with a built-in"),
    ("DEX", STRAIGHT, "clashes with a built-in"),
    ("SSP-mine", STRAIGHT, "clashes with a built-in"),
    ("1st", STRAIGHT, "must start with a letter"),
    ("mine", "runs/nowhere/model.zip", "no such file"),
    ("mine", "policy.onnx", "neither an SB3 model zip"),
    ("mine", "no_such_module_xyz:make", "cannot import module 'no_such_module_xyz'"),
    ("mine", "bench_user_agents:absent", "has no function 'absent'"),
    ("mine", "bench_user_agents:NOT_CALLABLE", "has no function 'NOT_CALLABLE'"),
    ("mine", 3, "must be a string"),
])
def test_bad_entries_are_one_line_errors_naming_the_key(name: str, spec: Any, match: str
                                                        ) -> None:
    with pytest.raises(ValueError, match=match) as info:
        agent_spec(name, spec, "my.toml")
    assert str(info.value).startswith(f"my.toml: custom_policies.{name}")
    assert "\n" not in str(info.value)


def test_profile_table_names_and_digests(tmp_path: Path) -> None:
    policy = tmp_path / "p.pt"
    policy.write_bytes(b"one")
    toml = tmp_path / "mine.toml"
    toml.write_text(f'tasks = ["NeedleReach"]\nzones = ["cylinder"]\n'
                    f'policies = ["clf", "mine", "straight"]\n[paths]\nenabled = false\n'
                    f'[custom_policies]\nmine = "{policy}"\nstraight = "{STRAIGHT}"\n')
    cfg = load_config(toml)
    specs = custom_specs(cfg)
    assert specs["mine"].kind == "policy-file" and specs["straight"].kind == "factory"
    before = specs["mine"].digest
    policy.write_bytes(b"two")
    assert custom_specs(cfg)["mine"].digest != before  # the content, not the name
    assert cfg.trained_policies == []  # never trained here
    with pytest.raises(ValueError, match=r"custom_policies \['mine'\] are not in policies"):
        BenchmarkConfig(policies=["clf"], custom_policies={"mine": str(policy)})
    with pytest.raises(ValueError, match="name it in \\[custom_policies\\]"):
        BenchmarkConfig(policies=["mine"])
    with pytest.raises(ValueError, match="custom_policies must be a table"):
        BenchmarkConfig.from_dict({"custom_policies": "x.zip"})
    added = with_custom_policies(cfg, {"again": STRAIGHT})
    assert added.policies[-1] == "again" and "again" not in cfg.policies
    assert method_name("mine", False) == "mine" and method_name("mine", True) == "SSP-mine"
    assert method_name("dp", True) == "SSP-DP"


def test_agent_adapter_takes_callables_and_sb3_style_predict() -> None:
    obs = {"observation": np.zeros(13), "achieved_goal": np.zeros(3),
           "desired_goal": np.array([0.01, 0.0, 0.0])}
    from bench_user_agents import Stalled, straight_at_goal

    a, state = AgentAdapter(straight_at_goal("x"), "straight", (5,)).predict(obs)
    np.testing.assert_allclose(a, [1, 0, 0, 0, 0])
    assert state is None and a.dtype == np.float32
    np.testing.assert_array_equal(AgentAdapter(Stalled(), "s", (5,)).predict(
        obs, episode_start=np.array([True]))[0], np.zeros(5))

    class Recurrent:  # SB3's full signature: the state it returns comes back next call
        def __init__(self) -> None:
            self.seen: list[Any] = []

        def predict(self, obs: Any, state: Any = None, episode_start: Any = None,
                    deterministic: bool = False) -> tuple[np.ndarray, Any]:
            self.seen.append((state, deterministic))
            return np.ones(5), (0 if state is None else state + 1)

    rec = Recurrent()
    agent = AgentAdapter(rec, "rec", (5,))
    for _ in range(3):
        agent.predict(obs)
    assert rec.seen == [(None, True), (0, True), (1, True)]
    with pytest.raises(ValueError, match="returned an action of shape \\(3,\\)"):
        AgentAdapter(lambda o: np.zeros(3), "short", (5,)).predict(obs)
    with pytest.raises(ValueError, match="neither predict"):
        AgentAdapter(3, "three", (5,))


def test_cli_policy_adds_to_the_profile(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                        ) -> None:
    toml = tmp_path / "p.toml"
    toml.write_text('tasks = ["NeedleReach"]\nzones = ["cylinder"]\npolicies = ["clf"]\n'
                    'constraints = ["spatial"]\nseeds = [0]\nrollouts = 1\n'
                    '[paths]\nenabled = false\n')
    out = tmp_path / "run"
    assert main(["benchmark", "--config", str(toml), "--out", str(out), "--status",
                 "--policy", f"straight={STRAIGHT}", "--policy", f"again={STRAIGHT}"]) == 0
    assert "cells: 0 done, 6 to evaluate" in capsys.readouterr().out  # 3 policies x 2 layers
    for bad, match in ((["--policy", "straight"], "expected NAME=SPEC"),
                       (["--policy", f"dp={STRAIGHT}"], "custom_policies.dp"),
                       (["--policy", "m=none.zip"], "custom_policies.m: no such file")):
        try:
            rc = main(["benchmark", "--config", str(toml), "--status", *bad])
        except SystemExit as exc:  # argparse's own errors
            rc = exc.code
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and len(err) == 1 and match in err[0], err


def _rows(results_md: Path) -> dict[str, dict[str, Any]]:
    return {r["method"]: r for r in parse_main_table(results_md.read_text())}


@pytest.mark.slow
def test_own_agents_appear_as_bare_and_ssp_rows_and_edits_are_evaluated_again(
        tmp_path: Path) -> None:
    zip_path = tmp_path / "mine.zip"
    model = _tiny_sac_zip(zip_path)
    cfg = BenchmarkConfig(
        name="own", tasks=["NeedleReach"], zones=["cylinder"], policies=["mine", "straight"],
        custom_policies={"mine": str(zip_path), "straight": STRAIGHT}, seeds=[0], rollouts=1,
        task_space={"demos": 10}, paths={"enabled": False}, workers=1)
    out = tmp_path / "run"
    run = run_benchmark(cfg, out, workers=1, progress=False)
    assert run.computed["evaluate"] == 4
    rows = _rows(out / "results.md")
    assert set(rows) == {"mine", "SSP-mine", "straight", "SSP-straight"}
    assert rows["straight"]["collision"] == 1.0  # straight at the goal: through the zone
    assert rows["SSP-straight"]["collision"] == 0.0 and rows["SSP-mine"]["collision"] == 0.0
    assert all(np.isfinite(r["inference_ms"]) for r in rows.values())  # every metric is there

    # unchanged files: everything from the cache; an edited zip: its cells again
    assert run_benchmark(cfg, out, workers=1, progress=False).computed["evaluate"] == 0
    with torch.no_grad():
        model.policy.actor.mu.bias += 0.5
    model.save(zip_path)
    again = run_benchmark(cfg, out, workers=1, progress=False)
    assert again.computed["evaluate"] == 2 and again.cached["evaluate"] == 2

    # a live object, through evaluate_agents (the SB3 model itself, and a plain callable)
    from bench_user_agents import straight_at_goal

    live = evaluate_agents({"live": model, "heads": straight_at_goal("SSP/NeedleReach-v0")},
                           tasks=["NeedleReach"], zones=["cylinder"], rollouts=1,
                           task_space={"demos": 10}, demo_root=tmp_path / "demos",
                           out=tmp_path / "live")
    assert {r["method"] for r in live} == {"live", "SSP-live", "heads", "SSP-heads"}
    rows = _rows(tmp_path / "live" / "results.md")
    assert set(rows) == {"live", "SSP-live", "heads", "SSP-heads"}
    assert rows["heads"]["collision"] == 1.0 and rows["SSP-heads"]["collision"] == 0.0
    assert rows["SSP-live"]["collision"] == 0.0
