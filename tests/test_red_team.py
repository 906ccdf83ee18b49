"""Bad input, as a new user would give it: wrong types, impossible physics, configs that would
run the wrong thing, and every command-line failure as one line with exit status 2.

Each case asserts the exception type and that the message names the culprit (the parameter,
flag, key or file). The second half walks the public constructors (envs through ``gym.make``,
the monitor, the learners, the loaders) and every typed command-line flag with wrong-typed
values and asserts that each is refused. Files and writers: ``tests/test_red_team_files.py``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import ssp_gym  # noqa: F401  (registers the ids)
from ssp_gym.cli import build_parser, main

TASKS = ("SSP/NeedleReach-v0", "SSP/NeedlePick-v0", "SSP/GauzeRetrieve-v0",
         "SSP/PegTransfer-v0", "SSP/PathFollow-v0", "SSP/NeedleRegrasp-v0",
         "SSP/BiPegTransfer-v0")
#: The two-arm tasks' own keyword (and its kind).
BIMANUAL_KWARGS = {"instrument_clearance": "real"}


def _one_line(capsys: pytest.CaptureFixture[str], command: str) -> str:
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith(f"ssp-gym {command}: error: "), err
    assert "Traceback" not in err
    return lines[0]


def _fails(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    """Run ``argv``; it must exit with status 2 and one line naming the command."""
    try:
        rc = main(argv)
    except SystemExit as exc:
        rc = exc.code
    assert rc == 2
    return _one_line(capsys, argv[0])


# ------------------------------------------------------------------ env: types and physics
@pytest.mark.parametrize(("kwargs", "error", "match"), [
    ({"control_dt": True}, TypeError, "control_dt must be a real number, got True"),
    ({"physics_substeps": True}, TypeError, "physics_substeps must be an integer, got True"),
    ({"physics_substeps": 10.0}, TypeError, "physics_substeps must be an integer"),
    ({"control_dt": 0.3}, ValueError, r"control_dt must be in \(0, 0.2\], got 0.3: the physics "
     r"step control_dt / physics_substeps must stay <= 0.02 s"),
    ({"control_dt": 1e9}, ValueError, "control_dt must be in .*needle and the gauze sink"),
    ({"control_dt": float("nan")}, ValueError, "control_dt must be a finite number"),
    ({"physics_substeps": 10**9}, ValueError, r"physics_substeps must be in \[1, 1000\]"),
    ({"max_position_step": 1.0}, ValueError, "max_position_step must be in .*workspace box"),
    ({"max_yaw_step": 7.0}, ValueError, "max_yaw_step must be in"),
    ({"servo_time_constant": 0.001}, ValueError,
     r"servo_time_constant must be in \[0.01, inf\).*cannot be realised"),
    ({"terminate_on_collision": "no"}, TypeError, "terminate_on_collision must be a bool"),
    ({"render_width": 320.0}, TypeError, "render_width must be an integer"),
])
def test_env_types_and_physical_limits(kwargs: dict[str, Any], error: type[Exception],
                                       match: str) -> None:
    with pytest.raises(error, match=match):
        gym.make("SSP/NeedlePick-v0", **kwargs)


def test_a_huge_physics_substeps_errors_at_once_instead_of_hanging() -> None:
    t0 = time.perf_counter()
    with pytest.raises(ValueError, match="physics_substeps"):
        gym.make("SSP/NeedleReach-v0", physics_substeps=10**9)
    assert time.perf_counter() - t0 < 2.0


def test_the_limits_leave_the_stable_settings_alone() -> None:
    """A coarser control period with more substeps keeps the physics step; the limit's edge
    and the default are accepted."""
    for kwargs in ({"control_dt": 1.0, "physics_substeps": 50}, {"physics_substeps": 5},
                   {"servo_time_constant": 0.01}):
        env = gym.make("SSP/NeedlePick-v0", **kwargs)
        obs, _ = env.reset(seed=0)
        for _ in range(3):
            obs, *_ = env.step(np.zeros(5))
        assert obs["observation"][9] > -0.002  # the needle stays on the tray
        env.close()


# ------------------------------------------------------------------ monitor
@pytest.mark.parametrize(("kwargs", "error", "match"), [
    ({"inflation": "2"}, TypeError, "inflation must be a real number"),
    ({"inflation": 0.5}, ValueError, r"inflation must be in \[1, inf\)"),
    ({"feed_filter": "no"}, TypeError, "feed_filter must be a bool"),
    ({"across_episodes": 1}, TypeError, "across_episodes must be a bool"),
    ({"action_indices": [2.9, 0.1, 1.5, 3.0]}, TypeError, "action_indices must hold integer"),
    ({"action_indices": [0, 1, 2, 7]}, ValueError, r"action_indices entries must be in \[0, 4\]"),
    ({"e_sdot": [np.nan] * 6}, ValueError, "e_sdot must be finite"),
    ({"e_s": [0.1, 0.1]}, ValueError, "e_s must have 6 entries"),
    ({"state_fn": 3}, TypeError, "state_fn must be a function"),
])
def test_monitor_arguments(kwargs: dict[str, Any], error: type[Exception], match: str) -> None:
    from ssp_gym.wrappers import UncertaintyMonitorWrapper

    env = gym.make("SSP/NeedleReach-v0")
    with pytest.raises(error, match=match):
        UncertaintyMonitorWrapper(env, **kwargs)
    env.close()


# ------------------------------------------------------------------ config files
@pytest.mark.parametrize(("toml", "match"), [
    ("", "the benchmark config is empty: it would run the whole default grid"),
    ("# only a comment\n", "the benchmark config is empty"),
    ('[paths]\nenabled = "no"', r"\[paths\] enabled must be true or false, got 'no'"),
    ("[paths]\nepisodez = 3", r"unknown \[paths\] key 'episodez'; did you mean 'episodes'\?"),
    ("[paths]\nenabled = false\nepisodez = 3", r"unknown \[paths\] key 'episodez'"),
    ('polices = ["clf"]', r"unknown benchmark config key 'polices'; did you mean 'policies'\?"),
    ("[filter]\ngama = 5.0", r"unknown \[filter\] key 'gama'; did you mean 'gamma'\?"),
    ("[task_space]\nradus = 1.0", r"unknown \[task_space\] key 'radus'; did you mean 'radius'"),
    ("[clf]\nbeta_ = 3.0", r"unknown \[clf\] key 'beta_'; did you mean 'beta'\?"),
    ("[budgets]\ndexx = 10", r"unknown \[budgets\] key 'dexx'; did you mean 'dex'\?"),
    ('[clf]\nposition_only = "no"', "position_only must be a bool"),
    ('safety = ["no"]', "safety must be a list of booleans"),
])
def test_benchmark_config_refusals(tmp_path: Path, toml: str, match: str) -> None:
    from ssp_gym.benchmark import load_config

    path = tmp_path / "profile.toml"
    path.write_text(toml)
    with pytest.raises(ValueError, match=match) as exc:
        load_config(path)
    assert str(path) in str(exc.value)


def test_a_binary_config_names_its_file(tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "weights.toml"
    path.write_bytes(b"\x80\x04\x95\xff\x00 binary \xfe\xff")
    line = _fails(["benchmark", "--config", str(path)], capsys)
    assert str(path) in line and "not a TOML file (not UTF-8 text" in line


def test_the_path_experiment_table_is_checked_even_disabled() -> None:
    from ssp_gym.benchmark import BenchmarkConfig
    from ssp_gym.benchmark.paths.config import PathExperimentConfig

    with pytest.raises(ValueError, match=r"did you mean 'episodes'\?"):
        BenchmarkConfig(paths={"enabled": False, "episodez": 3})
    with pytest.raises(ValueError, match=r"\[paths\] enabled must be true or false"):
        BenchmarkConfig(paths={"enabled": "no"})
    with pytest.raises(ValueError, match=r"did you mean 'ablation_episodes'\?"):
        PathExperimentConfig(ablation_epsiodes=3)


def test_stress_profile_tables() -> None:
    from ssp_gym.benchmark.stress import StressConfig

    with pytest.raises(ValueError, match="stress profile is empty"):
        StressConfig.from_dict({})
    with pytest.raises(ValueError, match=r"unknown stress profile key 'episods'; did you mean "
                       r"'episodes'\?"):
        StressConfig.from_dict({"name": "mine", "episods": 3})
    with pytest.raises(TypeError, match="chunk must be an integer, got True"):
        StressConfig.from_dict({"name": "mine", "chunk": True})
    cfg = StressConfig.from_dict({"name": "mine", "tasks": ["SSP/NeedleReach-v0"]})
    assert cfg.tasks == ("SSP/NeedleReach-v0",)


# ------------------------------------------------------------------ command line
@pytest.mark.parametrize(("argv", "match"), [
    (["collect", "--env", "SSP/NeedleReach-v0", "--action-noise", "inf"],
     "argument --action-noise: must be a finite number, got 'inf'"),
    (["collect", "--env", "SSP/NeedleReach-v0", "--action-noise", "-0.1"],
     "argument --action-noise: must be >= 0"),
    (["stress", "--max-units", "-1"], "argument --max-units: must be >= 0, got -1"),
    (["train-dynamics", "--dataset", "x/y-v0", "--out", "m.pt", "--val-fraction", "2"],
     "argument --val-fraction: must be in [0, 1]"),
    (["train", "--algo", "dp", "--env", "SSP/NeedleReach-v0", "--dp-lr", "nan"],
     "argument --dp-lr: must be a finite number"),
])
def test_flag_errors_name_the_flag(argv: list[str], match: str,
                                   capsys: pytest.CaptureFixture[str]) -> None:
    assert match in _fails(argv, capsys)


def test_benchmark_backend_ray_without_ray_is_one_line(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    out = tmp_path / "run"
    line = _fails(["benchmark", "--profile", "quick", "--backend", "ray", "--out", str(out)],
                  capsys)
    assert "--backend ray needs Ray, which is not installed: pip install 'ssp-gym[ray]'" in line
    assert not out.exists()  # refused before anything is written


def test_train_dynamics_into_a_folder_fails_before_training(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    folder = tmp_path / "models"
    folder.mkdir()
    t0 = time.perf_counter()
    line = _fails(["train-dynamics", "--dataset", "ssp/NeedleReach/expert-v0", "--root",
                   str(tmp_path / "none"), "--out", str(folder)], capsys)
    assert f"--out {folder} is a folder" in line
    assert time.perf_counter() - t0 < 5.0  # checked before any data is read


def test_collect_action_noise_inf_blames_the_noise_not_the_expert() -> None:
    from ssp_gym.data import collect_demonstrations

    with pytest.raises(ValueError, match="action_noise must be a finite number"):
        collect_demonstrations("SSP/NeedleReach-v0", 1, action_noise=float("inf"))


def test_exact_env_ids_for_pretrained_lookups() -> None:
    from ssp_gym.policies import load_pretrained

    with pytest.raises(ValueError, match="'SSP/NeedlePick-v1' is not an SSP task") as exc:
        load_pretrained("dex", "SSP/NeedlePick-v1")
    assert "SSP/NeedlePick-v0" in str(exc.value)  # names the available ids


# ------------------------------------------------------------------ walks: every public entry
#: Wrong-typed values for each kind of parameter (a string for a bool, a float or True for an
#: integer, a string or True for a real number).
WRONG = {"bool": ["no", 1, None], "int": [True, 2.5, "3"], "real": [True, "0.1", None]}
#: The env keywords and their kind.
ENV_KWARGS = {"terminate_on_collision": "bool", "control_dt": "real",
              "physics_substeps": "int", "max_position_step": "real", "max_yaw_step": "real",
              "servo_time_constant": "real", "render_width": "int", "render_height": "int"}


@pytest.mark.parametrize("env_id", TASKS)
def test_walk_env_keywords_with_wrong_types(env_id: str) -> None:
    two_arms = env_id in ("SSP/NeedleRegrasp-v0", "SSP/BiPegTransfer-v0")
    for name, kind in {**ENV_KWARGS, **(BIMANUAL_KWARGS if two_arms else {})}.items():
        for value in WRONG[kind]:
            with pytest.raises((TypeError, ValueError), match=name):
                gym.make(env_id, **{name: value})


def test_walk_monitor_keywords_with_wrong_types() -> None:
    from ssp_gym.wrappers import UncertaintyMonitorWrapper

    env = gym.make("SSP/NeedleReach-v0")
    for name, kind in (("inflation", "real"), ("feed_filter", "bool"),
                       ("across_episodes", "bool")):
        for value in WRONG[kind]:
            if value is None and kind == "real":
                continue
            with pytest.raises((TypeError, ValueError), match=name):
                UncertaintyMonitorWrapper(env, **{name: value})
    env.close()


def _learner_cases() -> list[tuple[Any, str, str]]:
    """``(constructor taking one keyword, keyword, kind)`` of the learners' public
    settings."""
    from ssp_gym.dynamics import TrainConfig
    from ssp_gym.policies import CLFPolicy
    from ssp_gym.policies.bc import BCConfig
    from ssp_gym.policies.dex import DEX
    from ssp_gym.policies.diffusion_training import DiffusionConfig

    def train_config(**kw: Any) -> Any:
        return TrainConfig(**kw).validate()

    def dex(**kw: Any) -> Any:
        return DEX(None, None, **kw)  # the types are checked before the env or demos are read

    def clf(**kw: Any) -> Any:
        return CLFPolicy(None, **kw)

    return [
        (BCConfig, "epochs", "int"), (BCConfig, "lr", "real"), (BCConfig, "seed", "int"),
        (DiffusionConfig, "goal_relative", "bool"), (DiffusionConfig, "n_obs", "int"),
        (DiffusionConfig, "eta", "real"), (DiffusionConfig, "gripper_entry", "int"),
        (train_config, "keep_best", "bool"), (train_config, "epochs", "int"),
        (train_config, "lr", "real"), (train_config, "coverage_simultaneous", "bool"),
        (dex, "prefill_demos", "bool"), (dex, "buffer_size", "int"), (dex, "k", "int"),
        (dex, "tau", "real"), (dex, "updates_per_episode", "real"),
        (clf, "position_only", "bool"), (clf, "via_patience", "int"), (clf, "beta", "real"),
    ]


def test_walk_learner_settings_with_wrong_types() -> None:
    for make, name, kind in _learner_cases():
        for value in WRONG[kind]:
            if value is None and name == "gripper_entry":
                continue  # None: no gripper entry, a documented value
            with pytest.raises((TypeError, ValueError), match=name):
                make(**{name: value})


def test_walk_train_policy_and_loaders_with_wrong_types(tmp_path: Path) -> None:
    from ssp_gym.data import collect_demonstrations, load_transitions
    from ssp_gym.data.episodes import Episode
    from ssp_gym.dynamics import ControlAffineODE, pretrained
    from ssp_gym.policies import load_policy, train_policy

    for name, kind in (("safety", "bool"), ("steps", "int"), ("demos", "int"),
                       ("seed", "int"), ("overwrite", "bool"), ("n_envs", "int")):
        for value in WRONG[kind]:
            if value is None and name == "steps":
                continue  # None: the algorithm's default budget
            with pytest.raises((TypeError, ValueError), match=name):
                train_policy("clf", "SSP/NeedleReach-v0", out=tmp_path / "x", **{name: value})
    assert not (tmp_path / "x").exists()  # refused before anything was written
    for name, kind in (("num_episodes", "int"), ("overwrite", "bool"), ("seed", "int"),
                       ("action_noise", "real")):
        for value in WRONG[kind]:
            kwargs = {"num_episodes": 1, name: value}
            with pytest.raises((TypeError, ValueError), match=name):
                collect_demonstrations("SSP/NeedleReach-v0", root=tmp_path / "d", **kwargs)
    with pytest.raises(TypeError, match="state_indices must hold integer"):
        ControlAffineODE(state_indices=[0.0, 1, 2])
    with pytest.raises(TypeError, match="hidden widths must be an integer, got True"):
        ControlAffineODE(hidden=(True,))
    with pytest.raises(TypeError, match="substeps must be an integer"):
        ControlAffineODE(substeps=1.5)
    with pytest.raises(TypeError, match="position_only must be a bool"):
        pretrained("SSP/NeedleReach-v0", position_only="no")
    episode = Episode(np.zeros((3, 7)), np.zeros((2, 5)), 0)
    with pytest.raises(TypeError, match="observation indices must hold integer"):
        load_transitions([episode], state_indices=[2.9, 0.1])
    with pytest.raises(TypeError, match="allow_other_task must be a bool"):
        load_policy(Path(ssp_gym.__file__).parent / "policies" / "pretrained" /
                    "bc-NeedleReach.pt", allow_other_task="yes")


def _typed_options() -> list[tuple[str, str, Any]]:
    """``(command, flag, type)`` of every typed single-value option of ``ssp-gym``."""
    parser = build_parser()
    out = []
    for command, sub in parser.commands.items():
        for action in sub._actions:
            if (action.option_strings and action.type not in (None, str, Path)
                    and action.nargs is None):  # (a path or a name takes any string)
                out.append((command, action.option_strings[0], action.type))
    return out


def test_the_flag_walk_covers_the_commands() -> None:
    commands = {c for c, _, _ in _typed_options()}
    assert {"collect", "train", "train-dynamics", "evaluate", "benchmark", "stress",
            "make-pretrained dynamics", "make-pretrained policies", "demo",
            "dev render-docs"} <= commands


@pytest.mark.parametrize(("command", "flag", "kind"), _typed_options(),
                         ids=lambda v: v if isinstance(v, str) else "")
def test_walk_every_typed_flag_with_wrong_types(command: str, flag: str, kind: Any,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    """A string where a number is expected (``true``), a non-finite number (``nan``) and, for
    integer flags, a fraction (``2.5``) are refused by the parser, naming the flag."""
    parser = build_parser().commands[command]
    bad = ["true", "nan"]
    try:
        is_int = isinstance(kind("3"), int)
    except (argparse.ArgumentTypeError, ValueError, TypeError):
        is_int = False
    if is_int:
        bad.append("2.5")
    for value in bad:
        with pytest.raises(SystemExit) as exc:
            parser.parse_args([flag, value])
        assert exc.value.code == 2
        line = _one_line(capsys, command)
        assert f"argument {flag}" in line, line
