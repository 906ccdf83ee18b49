"""The README's coverage table from a ``make-pretrained`` ``summary.json``.

Usage::

    python benchmarks/coverage_table.py [ssp_gym/dynamics/pretrained/summary.json] [--level 0.995]

One row per fresh source: transitions per model, the worst ``e_sdot`` and ``e_s`` dimension over
the models (with the model and the dimension), how many (model, dimension) pairs are below the
level, and how many of those are *significantly* below it: a one-sided test of "coverage >=
level" rejecting at 5 % with the episodes as the independent draws
(:meth:`ssp_gym.dynamics.coverage_stats.Coverage.p_values`, cluster-robust), and, for comparison,
the exact binomial test that treats every transition as independent
(:func:`ssp_gym.dynamics.coverage_stats.coverage_p_value`; it overstates the evidence when the
misses cluster in a few episodes). Each of those tests one pair at 5 %, so over many pairs
about 5 % of those at exactly the level are flagged; the next column tests all the source's
pairs together (Holm's step-down procedure at a family-wise 5 %,
:func:`ssp_gym.dynamics.coverage_stats.holm_below_level`): a pair flagged there is evidence
against the level that the number of pairs does not explain. A summary written before the
episode counts were recorded gives the binomial test in both per-pair columns.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

#: Row order and labels (sources missing from the summary are left out).
SOURCES: dict[str, str] = {
    "expert": "scripted expert",
    "noisy-expert": "noisy expert (std 0.3)",
    "random": "random actions",
    "adversary": "adversary (full speed at the sphere's centre)",
    "random-walls": "random actions pressing on the workspace walls (outside the domain)",
    "dex": "shipped DEX",
    "diffusion-policy": "shipped diffusion policy",
}
_FULL = ("x", "y", "z", "roll", "pitch", "yaw")
_POSITION = ("x", "y", "z")


def table(summary: dict[str, Any], level: float = 0.995, alpha: float = 0.05,
          sources: dict[str, str] | None = None) -> str:
    """The Markdown table (module doc); ``sources``: the rows (source key -> label, default
    :data:`SOURCES`; ``benchmarks/coverage_filtered.py`` passes its filtered ones)."""
    from ssp_gym.dynamics.coverage_stats import Coverage, coverage_p_value, holm_below_level

    rows = ["| fresh source | transitions (episodes) per model | worst `e_sdot` dimension "
            "(model, dim) | worst `e_s` dimension | (model, dim) pairs below the level | of them "
            "significantly below (p < 0.05), episodes as draws | the same, binomial test of "
            "independent transitions | significantly below with all the source's pairs tested "
            "together (Holm, family-wise 5 %) |", "|---|--:|---|---|--:|--:|--:|--:|"]
    for src, label in (SOURCES if sources is None else sources).items():
        n_tr: set[str] = set()
        worst = {"sdot_dims": (2.0, ""), "s_dims": (2.0, "")}
        pairs = below = significant = binomial = 0
        family: dict[str, Coverage] = {}  # this source's fresh set of every model
        for model, entry in sorted(summary.items()):
            cov = (entry.get("coverage_fresh") or {}).get(src) if isinstance(entry, dict) else None
            if cov is None:
                continue
            n = int(cov["num_transitions"])
            n_eps = int(cov.get("num_episodes", 0))
            n_tr.add(f"{n} ({n_eps})" if n_eps else str(n))
            family[model] = Coverage.from_dict(cov)
            p_values = family[model].p_values(level)
            for key, short in (("sdot_dims", "sdot"), ("s_dims", "s")):
                dims = cov[key]
                names = _FULL if len(dims) == len(_FULL) else _POSITION
                for i, c in enumerate(dims):
                    pairs += 1
                    if c < worst[key][0]:
                        worst[key] = (c, f"{model.removeprefix('SSP/')}, {names[i]}")
                    if c < level:
                        below += 1
                        significant += p_values[f"{short}[{i}]"] < alpha
                        binomial += coverage_p_value(c, n, level) < alpha
        if not pairs:
            continue
        cells = [f"{100 * worst[k][0]:.2f} % ({worst[k][1]})" for k in ("sdot_dims", "s_dims")]
        rows.append(f"| {label} | {'/'.join(sorted(n_tr))} | {cells[0]} | "
                    f"{cells[1]} | {below} of {pairs} | {significant} | {binomial} | "
                    f"{sum(map(len, holm_below_level(family, level, alpha).values()))} |")
    return "\n".join(rows) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("summary", nargs="?", type=Path,
                        default=Path("ssp_gym/dynamics/pretrained/summary.json"))
    parser.add_argument("--level", type=float, default=0.995)
    args = parser.parse_args()
    print(table(json.loads(args.summary.read_text()), args.level), end="")


if __name__ == "__main__":
    main()
