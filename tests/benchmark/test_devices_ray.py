"""The benchmark's devices: the profile keys, the cache keys (the device is not in them), the
GPU requests of Ray units on a local Ray runtime that declares fake GPUs, where each unit ran,
and ``--status``."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from ssp_gym.benchmark import BenchmarkConfig, benchmark_status, load_config, run_benchmark
from ssp_gym.benchmark.grid.placement import NOT_RECORDED, count_places, place_label
from ssp_gym.cli import main

BASE = dict(tasks=["NeedleReach"], zones=["none"], policies=["bc"], safety=[False], seeds=[0],
            paths={"enabled": False})


def test_device_keys_are_checked() -> None:
    for bad, what in (({"device": "gpu"}, "device must be"),
                      ({"device": 1}, "device must be"),
                      ({"gpus_per_unit": 1.5}, "gpus_per_unit must be"),
                      ({"gpus_per_unit": -1}, "gpus_per_unit must be"),
                      ({"gpus_per_unit": True}, "gpus_per_unit must be"),
                      ({"tf32": "yes"}, "tf32 must be"),
                      ({"device": "cpu", "gpus_per_unit": 1}, "GPUs they do not use")):
        with pytest.raises(ValueError, match=what):
            BenchmarkConfig.from_dict({**BASE, **bad})
    cfg = BenchmarkConfig.from_dict({**BASE, "device": "CUDA:1", "gpus_per_unit": 0.25})
    assert cfg.device == "cuda:1" and cfg.gpus_per_unit == 0.25
    assert BenchmarkConfig(**BASE, gpus_per_unit=2).gpus_per_unit == 2  # whole GPUs


def test_gpus_a_training_unit_requests() -> None:
    auto = BenchmarkConfig(**BASE)
    assert auto.device == "auto" and auto.gpus_per_unit is None and auto.tf32 is False
    assert auto.train_gpus(0.0) == 0.0 and auto.train_gpus(2.0) == 1.0  # auto: if the cluster has
    assert BenchmarkConfig(**BASE, device="cuda").train_gpus(0.0) == 1.0
    assert BenchmarkConfig(**BASE, device="cpu").train_gpus(4.0) == 0.0
    assert BenchmarkConfig(**BASE, gpus_per_unit=0.5).train_gpus(0.0) == 0.5
    assert BenchmarkConfig(**BASE, device="cuda", gpus_per_unit=0).train_gpus(8.0) == 0.0


def test_device_stays_out_of_the_training_keys_and_tf32_enters_them(tmp_path: Path) -> None:
    from ssp_gym.benchmark.grid.runner import _train_units

    key = ("SSP/NeedleReach-v0", "bc", 0)
    plain = _train_units(BenchmarkConfig(**BASE), tmp_path)[key]
    cuda = _train_units(BenchmarkConfig(**BASE, device="cuda", gpus_per_unit=0.5), tmp_path)[key]
    tf32 = _train_units(BenchmarkConfig(**BASE, tf32=True), tmp_path)[key]
    assert plain["key"] == cuda["key"]  # where, not what: a cached CPU training is reused
    assert plain["device"] == "auto" and cuda["device"] == "cuda"
    assert "tf32" not in plain and tf32["tf32"] is True and tf32["key"] != plain["key"]


def test_place_labels() -> None:
    cpu = {"host": "a", "device": "cpu"}
    gpu = {"host": "b", "device": "cuda:0 (NVIDIA H100)", "gpu_ids": ["3"], "node_ip": "10.0.0.2"}
    assert place_label(cpu) == "a (cpu)"
    assert place_label(gpu) == "b (cuda:0 (NVIDIA H100), Ray GPU 3)"
    assert place_label(None) == NOT_RECORDED
    assert count_places([cpu, gpu, cpu, None]) == {"a (cpu)": 2, "b (cuda:0 (NVIDIA H100), "
                                                   "Ray GPU 3)": 1, NOT_RECORDED: 1}


@pytest.mark.slow
def test_local_run_records_where_units_ran_and_status_prints_it(tmp_path: Path, capsys) -> None:
    cfg = dataclasses.replace(load_config("quick"), **BASE, pretrained=[], rollouts=1, demos=2,
                              budgets={"bc": 5}, workers=1, device="cpu")
    run_benchmark(cfg, tmp_path, progress=False)
    unit = json.loads((tmp_path / "policies" / "bc-NeedleReach-s0" / "unit.json").read_text())
    assert unit["ran_on"]["device"] == "cpu" and unit["ran_on"]["host"]
    (cell_file,) = (tmp_path / "cells").glob("*.json")
    assert json.loads(cell_file.read_text())["ran_on"]["device"] == "cpu"
    status = benchmark_status(cfg, tmp_path)
    assert status["train"][0]["ran_on"] == unit["ran_on"]
    label = place_label(unit["ran_on"])
    assert status["places"] == {"train": {label: 1}, "cells": {label: 1}}
    config = tmp_path / "profile.toml"
    config.write_text('tasks = ["NeedleReach"]\nzones = ["none"]\npolicies = ["bc"]\n'
                      'safety = [false]\nseeds = [0]\nrollouts = 1\ndemos = 2\n'
                      '[budgets]\nbc = 5\n[paths]\nenabled = false\n')
    assert main(["benchmark", "--config", str(config), "--out", str(tmp_path), "--status",
                 "--device", "cpu"]) == 0
    out = capsys.readouterr().out
    assert out.count(f"ran on {label}: 1") == 2  # the training and the cell


def test_cli_device_options_are_checked(tmp_path: Path, capsys) -> None:
    status = ["benchmark", "--profile", "quick", "--out", str(tmp_path), "--status"]
    for args in (["--device", "gpu"], ["--gpus-per-unit", "1.5"], ["--gpus-per-unit", "x"]):
        with pytest.raises(SystemExit) as exc:
            main([*status, *args])
        assert exc.value.code == 2 and f"argument {args[0]}" in capsys.readouterr().err
    assert main([*status, "--device", "cpu", "--gpus-per-unit", "1"]) == 2
    assert "GPUs they do not use" in capsys.readouterr().err


@pytest.mark.slow
def test_ray_training_units_get_gpus_and_evaluation_units_do_not(tmp_path: Path) -> None:
    """A local Ray runtime declaring two (fake) GPUs: a profile asking half a GPU per training
    gets its training placed with a GPU id, and its cell with none. Torch sees no CUDA device
    here, so the training itself runs on the CPU ("auto")."""
    ray = pytest.importorskip("ray", reason="Ray is not installed (pip install 'ssp-gym[ray]')")
    cfg = dataclasses.replace(load_config("quick"), **BASE, pretrained=[], rollouts=1, demos=2,
                              budgets={"bc": 5}, gpus_per_unit=0.5)
    ray.init(num_cpus=2, num_gpus=2, include_dashboard=False, log_to_driver=False)
    try:
        run = run_benchmark(cfg, tmp_path, backend="ray", progress=False)
    finally:
        ray.shutdown()
    assert run.computed["train"] == 1 and run.computed["evaluate"] == 1
    unit = json.loads((tmp_path / "policies" / "bc-NeedleReach-s0" / "unit.json").read_text())
    (cell_file,) = (tmp_path / "cells").glob("*.json")
    cell = json.loads(cell_file.read_text())
    assert unit["ran_on"]["gpu_ids"] in (["0"], ["1"])  # Ray gave the training a GPU
    assert cell["ran_on"]["gpu_ids"] == []  # and the evaluation none
    assert cell["ran_on"]["device"] == "cpu" and "node_ip" in unit["ran_on"]
    places = benchmark_status(cfg, tmp_path)["places"]
    (train_label,) = places["train"]
    assert "Ray GPU" in train_label and "Ray GPU" not in next(iter(places["cells"]))
