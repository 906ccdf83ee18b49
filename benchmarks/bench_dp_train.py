"""CPU time per diffusion-policy gradient step on one thread, for side-by-side comparisons of
two checkouts (run it with ``PYTHONPATH`` set to each, alternating).

One epoch of :func:`ssp_gym.policies.train_diffusion` over the task's 100 demonstrations, timed
with ``time.thread_time`` (other processes' use of the core is left out) and divided by the
gradient steps actually taken. ``--shared`` trains the network both sides of a comparison have
(no observation encoder, no goal-relative state), so the ratio is the training loop's; without
it the checkout's default network is timed::

    for r in 1 2 3; do
      PYTHONPATH=/path/to/old python benchmarks/bench_dp_train.py --shared --label old
      PYTHONPATH=$PWD python benchmarks/bench_dp_train.py --shared --label new
    done
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time

import torch

from ssp_gym.policies import DiffusionConfig, demonstrations, train_diffusion


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--env", default="SSP/PegTransfer-v0")
    p.add_argument("--shared", action="store_true",
                   help="time the network both commits have (no encoder, no goal-relative state)")
    p.add_argument("--label", default="")
    args = p.parse_args()
    torch.set_num_threads(1)
    demos = demonstrations(args.env, 100, progress=False)
    fields = {f.name for f in dataclasses.fields(DiffusionConfig)}
    kwargs: dict[str, object] = {"cond_hidden": ()} if args.shared else {}
    if args.shared and "goal_relative" in fields:
        kwargs["goal_relative"] = False
    cfg = DiffusionConfig(epochs=1, **kwargs)  # type: ignore[arg-type]
    windows = demos.sequences(cfg.n_obs, cfg.horizon, cfg.idle_tail)[1].shape[0]
    steps = math.ceil(windows / cfg.batch_size)
    c0 = time.thread_time()
    train_diffusion(demos, cfg)
    ms = 1e3 * (time.thread_time() - c0) / steps
    print(f"{args.label} {ms:.2f} ms of CPU per gradient step ({steps} steps)")


if __name__ == "__main__":
    main()
