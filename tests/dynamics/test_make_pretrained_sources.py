"""The learned-policy coverage sources of ``ssp-gym make-pretrained``: where their files are
looked for, and that every rollout episode starts the policy afresh."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ssp_gym.data import collect_demonstrations, load_episodes
from ssp_gym.dynamics.make_pretrained import _EpisodicActor, policy_paths


def test_policy_paths_finds_train_and_shipped_layouts(tmp_path: Path) -> None:
    (tmp_path / "dex-NeedleReach-v0").mkdir()
    (tmp_path / "dex-NeedleReach-v0" / "policy.pt").write_bytes(b"x")
    (tmp_path / "dp-NeedleReach.pt").write_bytes(b"x")
    (tmp_path / "dp-NeedlePick.pt").write_bytes(b"x")
    assert policy_paths(tmp_path, "SSP/NeedleReach-v0") == {
        "dex": tmp_path / "dex-NeedleReach-v0" / "policy.pt",
        "diffusion-policy": tmp_path / "dp-NeedleReach.pt",
    }
    assert policy_paths(tmp_path, "SSP/PegTransfer-v0") == {}
    assert policy_paths(None, "SSP/NeedleReach-v0") == {}


def test_shipped_policies_folder_is_a_source_for_every_task() -> None:
    from ssp_gym.policies.pretrained import pretrained_root

    root = pretrained_root()
    for task in ("NeedleReach", "NeedlePick", "GauzeRetrieve", "PegTransfer"):
        assert set(policy_paths(root, f"SSP/{task}-v0")) == {"dex", "diffusion-policy"}


class _Recorder:
    """A policy with SB3's predict that records the episode-start flags it is given."""

    def __init__(self) -> None:
        self.flags: list[bool] = []

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        self.flags.append(bool(np.asarray(episode_start).item()))
        return np.zeros(5, dtype=np.float32), state


def test_episodic_actor_flags_the_first_step_of_every_collected_episode(tmp_path: Path) -> None:
    rec = _Recorder()
    ds = collect_demonstrations("SSP/NeedleReach-v0", 3, max_steps=4, seed=7,
                                dataset_id="ssp/NeedleReach/actor-test-v0",
                                policy=_EpisodicActor(rec), root=tmp_path, progress=False)
    episodes = load_episodes(ds)
    lengths = [len(e.actions) for e in episodes]
    assert len(episodes) == 3 and sum(lengths) == len(rec.flags)
    expected = [k == 0 for n in lengths for k in range(n)]
    assert rec.flags == expected
