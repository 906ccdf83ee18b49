#!/usr/bin/env bash
# Wheel smoke: build the wheel, install it into a fresh venv and run the main job from an empty
# directory, with the source tree not importable: what a user of a released package gets.
#
# The venv sees the installed dependencies (--system-site-packages: torch and the rest are
# reused, nothing is downloaded); the wheel goes in with --no-deps --no-index. The checkout is
# kept off the path (PYTHONPATH unset, run from an empty directory) and the script checks that
# `ssp_gym` is imported from the venv's site-packages (an editable install of the checkout in the
# base environment must not win). Then: `ssp-gym --help`, the quick profile found by name
# (--status), one task and zone of the quick profile run to its tables (the shipped DP, the CLF
# follower, bare and under the joint layer), `ssp-gym stress --profile quick` started (its first
# units), `ssp-gym demo` and `load_pretrained`.
set -euo pipefail
repo="$(cd "$(dirname "$0")/.." && pwd)"
py="${PYTHON:-python}"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
t0=$SECONDS
step() { echo "wheel smoke [$((SECONDS - t0)) s]: $*"; }

# Build from a copy of the package sources: setuptools reuses a build/ folder, so a stale one in
# the checkout could put files into the wheel that the sources no longer have.
mkdir -p "$work/src" "$work/dist" "$work/empty"
cp -R "$repo/pyproject.toml" "$repo/README.md" "$repo/ssp_gym" "$work/src/"
find "$work/src" -name __pycache__ -prune -exec rm -rf {} +
isolation=()
if "$py" -c "import setuptools" 2>/dev/null; then
    isolation=(--no-build-isolation)  # the installed setuptools: no download
fi
step "building the wheel"
"$py" -m pip wheel --quiet --no-deps "${isolation[@]}" -w "$work/dist" "$work/src"
wheel=("$work"/dist/ssp_gym-*.whl)
step "installing ${wheel[0]##*/} into a fresh venv"
"$py" -m venv --system-site-packages "$work/venv"
vpy="$work/venv/bin/python"
"$vpy" -m pip install --quiet --no-deps --no-index --force-reinstall "${wheel[0]}"

cd "$work/empty"
unset PYTHONPATH
export OMP_NUM_THREADS=1 MPLBACKEND=Agg SSP_SMOKE_REPO="$repo"
"$vpy" - <<'EOF'
import os
import sysconfig
from pathlib import Path

import ssp_gym

where = Path(ssp_gym.__file__).resolve()
site = Path(sysconfig.get_paths()["purelib"]).resolve()
assert site in where.parents, f"ssp_gym imported from {where}, not from the venv's {site}"
assert Path(os.environ["SSP_SMOKE_REPO"]).resolve() not in where.parents, where
print(f"ssp_gym from {where}")
EOF
ssp="$work/venv/bin/ssp-gym"
"$ssp" --help > /dev/null

step "ssp-gym benchmark --profile quick --status"
"$ssp" benchmark --profile quick --status --out runs/benchmark-quick

step "one task and zone of the quick profile"
"$vpy" - <<'EOF'
import dataclasses

from ssp_gym.benchmark import load_config, run_benchmark
from ssp_gym.benchmark.grid.report import main_table, rollout_rows, summarise

cfg = dataclasses.replace(load_config("quick"), tasks=["NeedleReach"], zones=["cylinder"],
                          policies=["clf", "dp"], pretrained=["dp"], rollouts=1, workers=1,
                          paths={"enabled": False})
run = run_benchmark(cfg, "runs/quick-cell", progress=False)
assert len(run.cells) == 4 and run.computed["train"] == 0, run.computed
print(main_table(summarise(rollout_rows(run.cells))))
assert all(f.is_file() for f in map(__import__("pathlib").Path, run.files.values()))
EOF

step "ssp-gym stress --profile quick (its first units)"
set +e
"$ssp" stress --profile quick --workers 1 --max-units 10 --no-progress --out runs/stress-quick \
    > stress.log
rc=$?
set -e
grep -q "^PARTIAL: 10 units computed" stress.log || { cat stress.log; exit 1; }
[ "$rc" -eq 1 ]  # a partial run exits 1
[ "$(wc -l < runs/stress-quick/episodes.jsonl)" -ge 10 ]

step "ssp-gym demo"
"$ssp" demo --env SSP/NeedleReach-v0 --out demo.png
[ -s demo.png ]

step "load_pretrained"
"$vpy" -c "
import gymnasium as gym, ssp_gym
from ssp_gym.policies import load_pretrained
env = gym.make('SSP/NeedlePick-v0')
obs, _ = env.reset(seed=0)
for algo in ('dp', 'dex'):
    action, _ = load_pretrained(algo, 'NeedlePick').predict(obs, deterministic=True)
    assert env.action_space.contains(action.astype(env.action_space.dtype)), action
print('load_pretrained: dp, dex')
"
step "passed"
