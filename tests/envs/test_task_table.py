"""The task table (``ssp_gym.envs.registration.TASKS``) and its one env id -> task name map."""

from __future__ import annotations

import pytest

from ssp_gym.envs.registration import TASKS, task_name


def test_task_name_of_every_id_and_name() -> None:
    for t in TASKS:
        assert task_name(t.env_id) == t.name
        assert task_name(t.name) == t.name


def test_task_name_refuses_an_unknown_id() -> None:
    with pytest.raises(ValueError, match="unknown SSP task"):
        task_name("SSP/NoSuchTask-v0")


def test_lists_elsewhere_are_the_table_s() -> None:
    from ssp_gym.benchmark.stress import STRESS_TASKS
    from ssp_gym.wrappers.registration import SAFE_ENV_IDS

    assert STRESS_TASKS == tuple(t.env_id for t in TASKS if t.paper)
    assert sorted(SAFE_ENV_IDS.values()) == sorted(t.env_id for t in TASKS if t.safety_layer)
