"""The strict parameter checks every public constructor builds on (ssp_gym.validation)."""

import numpy as np
import pytest

from ssp_gym.validation import (
    check_bool,
    check_choice,
    check_index_list,
    check_int,
    check_real,
    check_vector,
)


@pytest.mark.parametrize("value", ["no", "False", 0, 1, None, 1.0])
def test_bool_refuses_non_bools(value):
    with pytest.raises(TypeError, match="robust must be a bool"):
        check_bool("robust", value)


def test_bool_accepts_numpy_bools():
    assert check_bool("robust", np.bool_(False)) is False


@pytest.mark.parametrize("value", [True, 2.0, 2.9, "3", None])
def test_int_refuses_non_integers(value):
    with pytest.raises(TypeError, match="physics_substeps must be an integer"):
        check_int("physics_substeps", value)


def test_int_range_names_limit_and_reason():
    with pytest.raises(ValueError, match=r"must be in \[1, 100\], got 1000: work per step"):
        check_int("physics_substeps", 1000, low=1, high=100, why="work per step")
    assert check_int("n", np.int32(7), low=1) == 7


@pytest.mark.parametrize("value", [True, "0.1", None, 1j])
def test_real_refuses_wrong_types(value):
    with pytest.raises(TypeError, match="control_dt must be a real number"):
        check_real("control_dt", value)


def test_real_refuses_non_finite_and_open_bounds():
    with pytest.raises(ValueError, match="finite"):
        check_real("gamma", float("inf"))
    with pytest.raises(ValueError, match=r"\(0, 1\]"):
        check_real("dt", 0.0, low=0.0, high=1.0, low_open=True)
    assert check_real("dt", 1, low=0.0, low_open=True) == 1.0
    assert check_real("t", float("inf"), allow_inf=True) == float("inf")


def test_choice_suggests_closest():
    with pytest.raises(ValueError, match="did you mean 'convex'"):
        check_choice("sampled_data", "convx", ("convex", "drift_box", "none"))
    assert check_choice("mode", "none", ("convex", "none")) == "none"
    with pytest.raises(ValueError):
        check_choice("delay", True, (0, 1, 2))  # True == 1 but is not an int choice


def test_index_list_refuses_floats_range_and_duplicates():
    with pytest.raises(TypeError, match="integer indices"):
        check_index_list("action_indices", [2.9, 0.1, 1.5])
    with pytest.raises(ValueError, match=r"in \[0, 4\]"):
        check_index_list("action_indices", [0, 5], bound=5)
    with pytest.raises(ValueError, match="distinct"):
        check_index_list("action_indices", [0, 0])
    assert check_index_list("i", np.array([2, 0, 1]), size=3, bound=5).tolist() == [2, 0, 1]


def test_vector_checks_size_type_and_range():
    with pytest.raises(TypeError):
        check_vector("e_s", "abc")
    with pytest.raises(TypeError):
        check_vector("e_s", [1.0, "a"])
    with pytest.raises(ValueError, match="3 entries"):
        check_vector("e_s", [1.0, 2.0], size=3)
    with pytest.raises(ValueError, match="finite"):
        check_vector("e_s", [1.0, np.nan])
    with pytest.raises(ValueError, match="e_s entries must be in"):
        check_vector("e_s", [1.0, -1.0], low=0.0)
    src = [1, 2]
    out = check_vector("v", src)
    assert out.dtype == np.float64 and out.tolist() == [1.0, 2.0]


def test_check_annotated_reads_the_type_hints():
    from dataclasses import dataclass
    from typing import Literal

    from ssp_gym.validation import check_annotated

    @dataclass
    class Settings:
        epochs: int = 1
        lr: float = 1e-3
        shuffle: bool = True
        widths: tuple[int, ...] = (8,)
        tail: int | None = None
        mode: Literal["a", "b"] = "a"
        label: str = "x"
        other: object = None  # not a hint the checks know: left alone

    check_annotated(Settings, vars(Settings(widths=[4, 4], tail=3, other="anything")))
    for bad, error in (({"epochs": True}, TypeError), ({"epochs": 2.0}, TypeError),
                       ({"lr": "1e-3"}, TypeError), ({"lr": float("nan")}, ValueError),
                       ({"shuffle": "no"}, TypeError), ({"widths": (8.5,)}, TypeError),
                       ({"widths": "8"}, TypeError), ({"tail": 1.5}, TypeError),
                       ({"mode": "c"}, ValueError), ({"label": 3}, TypeError)):
        with pytest.raises(error, match=next(iter(bad))):
            check_annotated(Settings, vars(Settings(**bad)))

    def train(steps: int, *, safety: bool = False, seed: int | None = 0) -> None:
        check_annotated(train, locals())

    train(5, seed=None)
    with pytest.raises(TypeError, match="safety must be a bool"):
        train(5, safety="no")
