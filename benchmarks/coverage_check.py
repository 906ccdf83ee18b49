"""The shipped models' error-bound coverage on a large independent set of one behaviour.

``make-pretrained`` checks every source on 100 fresh episodes, a set on which one episode with
a dozen misses moves a dimension's coverage by 0.1 %. This collects ``--episodes`` more of one
behaviour (reset seeds from ``--seed``, which ``make-pretrained`` uses nowhere) and prints, for
the full-pose and the position-only model of each task, the per-dimension coverage of ``e_sdot``
and ``e_s``, the cluster-robust standard error of the miss rate (the episodes as draws) and the
p-value of "coverage >= level" (:meth:`ssp_gym.dynamics.coverage_stats.Coverage.p_values`), then
the dimensions that Holm's procedure flags with all of the model's pairs tested together.

Usage::

    python benchmarks/coverage_check.py --tasks GauzeRetrieve --behaviour random \
        --episodes 1000 [--seed 300000] [--level 0.995]
"""

from __future__ import annotations

import argparse
import tempfile

DIMS = {6: ("x", "y", "z", "roll", "pitch", "yaw"), 3: ("x", "y", "z")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=["GauzeRetrieve"])
    parser.add_argument("--behaviour", default="random",
                        choices=("expert", "noisy-expert", "random"))
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=300_000)
    parser.add_argument("--level", type=float, default=0.995)
    parser.add_argument("--steps", type=int, default=100)
    args = parser.parse_args()

    from ssp_gym.data import collect_demonstrations, load_episodes
    from ssp_gym.dynamics.coverage_stats import holm_below_level
    from ssp_gym.dynamics.pretrained_models import pretrained
    from ssp_gym.dynamics.uncertainty import coverage

    with tempfile.TemporaryDirectory(prefix="ssp-gym-coverage-") as root:
        for task in args.tasks:
            env_id = f"SSP/{task}-v0"
            ds = collect_demonstrations(env_id, args.episodes, max_steps=args.steps,
                                        seed=args.seed, dataset_id=f"ssp/{task}/check-v0",
                                        behaviour=args.behaviour, behaviour_noise=0.3,
                                        root=root, overwrite=True, progress=True)
            episodes = load_episodes(ds)
            for position_only in (False, True):
                model = pretrained(env_id, position_only)
                cov = coverage(model, episodes)
                p = cov.p_values(args.level)
                names = DIMS.get(len(cov.sdot_dims), tuple(map(str, range(len(cov.sdot_dims)))))
                print(f"{env_id}{' (position)' if position_only else ''}: {args.behaviour}, "
                      f"{cov.num_episodes} episodes, {cov.num_transitions} transitions")
                for key, dims, ses in (("sdot", cov.sdot_dims, cov.sdot_se),
                                       ("s", cov.s_dims, cov.s_se)):
                    cells = [f"{n} {100 * c:.2f} % (se {100 * se:.2f}, p {p[f'{key}[{i}]']:.2f})"
                             for i, (n, c, se) in enumerate(zip(names, dims, ses))]
                    print(f"  e_{key}: " + "; ".join(cells))
                flagged = holm_below_level({"fresh": cov}, args.level)["fresh"]
                print(f"  significantly below {args.level}, all {2 * len(names)} pairs tested "
                      f"together (Holm, family-wise 5 %): {', '.join(flagged) or 'none'}")


if __name__ == "__main__":
    main()
