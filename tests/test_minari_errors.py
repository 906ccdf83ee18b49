"""Broken Minari datasets give a ValueError naming the file; a failed collection leaves nothing
behind, so Minari's own listing keeps working."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

from ssp_gym.data import collect_demonstrations, dataset_root, load_episodes
from ssp_gym.data.minari_io import dataset_exists, datasets_dir

DS = "tests/reach-v0"


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("minari")
    collect_demonstrations("SSP/NeedleReach-v0", 2, max_steps=3, dataset_id=DS, root=root,
                           progress=False)
    return root


def _copy(root: Path, name: str) -> Path:
    dst = root / "tests" / name
    shutil.copytree(root / DS, dst)
    return dst / "data"


def test_garbage_metadata_names_the_file(root: Path) -> None:
    data = _copy(root, "garbage-v0")
    (data / "metadata.json").write_text("{not json")
    with pytest.raises(ValueError, match=r"garbage-v0/data/metadata\.json: the metadata"):
        load_episodes("tests/garbage-v0", root=root)


def test_truncated_hdf5_names_the_file(root: Path) -> None:
    data = _copy(root, "truncated-v0")
    h5 = data / "main_data.hdf5"
    h5.write_bytes(h5.read_bytes()[: h5.stat().st_size // 3])
    with pytest.raises(ValueError, match=r"truncated-v0/data/main_data\.hdf5: .*cannot be read"
                       ) as err:
        load_episodes("tests/truncated-v0", root=root)
    # the message says how to get the data back, and doing so works
    msg = str(err.value)
    assert "--dataset-id tests/truncated-v0 --overwrite" in msg and f"--root {root}" in msg
    collect_demonstrations("SSP/NeedleReach-v0", 2, max_steps=3, dataset_id="tests/truncated-v0",
                           root=root, overwrite=True, progress=False)
    assert len(load_episodes("tests/truncated-v0", root=root)) == 2


def test_good_dataset_still_loads(root: Path) -> None:
    episodes = load_episodes(DS, root=root)
    assert len(episodes) == 2 and episodes[0].actions.shape == (3, 5)


def test_dataset_id_is_checked_before_anything_is_made(tmp_path: Path) -> None:
    for bad in ("bad_id", "ns/name", "x/ok-v0", ""):
        with pytest.raises(ValueError, match="dataset_id must look like"):
            collect_demonstrations("SSP/NeedleReach-v0", 1, max_steps=2, dataset_id=bad,
                                   root=tmp_path, progress=False)
    assert not any(tmp_path.iterdir())


def test_failure_while_writing_removes_the_half_written_dataset(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import minari

    def broken_writer(dataset_id: str, **_: object) -> None:
        # what minari does before it fails half-way: the folders exist, the data does not
        (Path(datasets_dir()) / dataset_id / "data").mkdir(parents=True)
        raise OSError("disk full")

    monkeypatch.setattr(minari, "create_dataset_from_buffers", broken_writer)
    with pytest.raises(OSError, match="disk full"):
        collect_demonstrations("SSP/NeedleReach-v0", 1, max_steps=2, dataset_id="new/ns/x-v0",
                               root=tmp_path, progress=False)
    assert not (tmp_path / "new").exists()
    assert list(tmp_path.parent.glob(f".{tmp_path.name}-staging-*")) == []  # cleaned up
    monkeypatch.undo()
    with dataset_root(tmp_path):
        assert minari.list_local_datasets() == {}


def test_overwrite_keeps_the_old_dataset_until_the_new_episodes_exist(root: Path) -> None:
    def failing_expert(obs: object) -> None:
        raise RuntimeError("expert crashed")

    with pytest.raises(RuntimeError, match="expert crashed"):
        collect_demonstrations("SSP/NeedleReach-v0", 1, max_steps=2, dataset_id=DS, root=root,
                               overwrite=True, policy=failing_expert, progress=False)
    assert len(load_episodes(DS, root=root)) == 2


def test_a_broken_dataset_elsewhere_in_the_store_does_not_break_demonstrations(
        root: Path) -> None:
    from ssp_gym.policies.demos import demonstrations

    (root / "broken_id" / "data").mkdir(parents=True)  # what older versions left behind
    demos = demonstrations("SSP/NeedleReach-v0", 2, root=root, dataset_id=DS)
    assert len(demos.episodes) == 2


def test_train_dynamics_names_a_broken_metadata_file(
        root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from ssp_gym.cli import main

    data = _copy(root, "badmeta-v0")
    (data / "metadata.json").write_text("[]")
    assert main(["train-dynamics", "--dataset", "tests/badmeta-v0", "--root", str(root),
                 "--out", str(tmp_path / "m.pt"), "--epochs", "1", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("ssp-gym train-dynamics: error: ") and "metadata.json" in err
    assert not (tmp_path / "m.pt").exists()


def test_a_dataset_being_written_is_invisible_until_complete(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import minari

    real = minari.create_dataset_from_buffers
    seen: list[bool] = []

    def watched(dataset_id: str, **kwargs: object) -> object:
        out = real(dataset_id=dataset_id, **kwargs)
        # written in full, not yet moved in: a reader of the store does not see it
        seen.append(dataset_exists(dataset_id, tmp_path))
        return out

    monkeypatch.setattr(minari, "create_dataset_from_buffers", watched)
    ds = collect_demonstrations("SSP/NeedleReach-v0", 2, max_steps=3, dataset_id="a/b/c-v0",
                                root=tmp_path, progress=False)
    assert seen == [False] and dataset_exists("a/b/c-v0", tmp_path)
    assert ds.total_episodes == 2 and str(tmp_path) in str(ds.spec.data_path)
    assert len(load_episodes("a/b/c-v0", root=tmp_path)) == 2
    monkeypatch.undo()
    with dataset_root(tmp_path):  # the namespaces' metadata came along
        assert "a/b/c-v0" in minari.list_local_datasets()
        assert (tmp_path / "a" / "b" / "namespace_metadata.json").is_file()
    assert list(tmp_path.parent.glob(f".{tmp_path.name}-staging-*")) == []


def test_a_second_collection_of_the_same_id_at_once_keeps_the_first(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Two processes collecting one id (two benchmark workers): the one that finishes first
    publishes its dataset, the other's identical copy is dropped, neither fails."""
    import minari

    real = minari.create_dataset_from_buffers
    calls = 0

    def racing(dataset_id: str, **kwargs: object) -> object:
        nonlocal calls
        calls += 1
        if calls == 1:  # "the other process" finishes while this one writes
            store = os.environ["MINARI_DATASETS_PATH"]
            os.environ["MINARI_DATASETS_PATH"] = str(tmp_path)
            try:
                collect_demonstrations("SSP/NeedleReach-v0", 1, max_steps=2,
                                       dataset_id=dataset_id, root=tmp_path, progress=False)
            finally:
                os.environ["MINARI_DATASETS_PATH"] = store
        return real(dataset_id=dataset_id, **kwargs)

    monkeypatch.setattr(minari, "create_dataset_from_buffers", racing)
    ds = collect_demonstrations("SSP/NeedleReach-v0", 3, max_steps=2, dataset_id="race/reach-v0",
                                root=tmp_path, progress=False, exist_ok=True)
    assert ds.total_episodes == 1  # the dataset in the store: the first one published
    assert len(load_episodes("race/reach-v0", root=tmp_path)) == 1
    assert list(tmp_path.parent.glob(f".{tmp_path.name}-staging-*")) == []
    # without exist_ok the caller is told, and the other process's dataset stays
    calls = 0
    with pytest.raises(ValueError, match="appeared in .* while this collection ran"):
        collect_demonstrations("SSP/NeedleReach-v0", 3, max_steps=2,
                               dataset_id="race/other-v0", root=tmp_path, progress=False)
    assert len(load_episodes("race/other-v0", root=tmp_path)) == 1
    # exist_ok on a dataset already there returns it without recording anything
    monkeypatch.undo()
    again = collect_demonstrations("SSP/NeedleReach-v0", 5, dataset_id="race/other-v0",
                                   root=tmp_path, progress=False, exist_ok=True)
    assert again.total_episodes == 1
    with pytest.raises(ValueError, match="not both"):
        collect_demonstrations("SSP/NeedleReach-v0", 1, dataset_id="race/other-v0",
                               root=tmp_path, overwrite=True, exist_ok=True)
