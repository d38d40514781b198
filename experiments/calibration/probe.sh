#!/usr/bin/env bash
# One probe of the simulator's calibration (docs/calibration.md): simulate the cpu profile's
# dataset with some SimConfig settings changed, train the section-8 reference networks on it
# and write its fitness table to results/calibration/cpu-<name>/fitness.md.
#   [SEEDS="0 1"] [JOBS=2] [SIZES="--maps-train 176"] experiments/calibration/probe.sh NAME [KEY=VALUE ...] [-- STAGES]
# SIZES: options of `mmx-bench data simulate` that change the profile's split sizes (frames, maps).
set -euo pipefail
name=$1; shift
sets=(); stages="lidar_only single_camera three_cameras windows"
while [ $# -gt 0 ]; do
  if [ "$1" = "--" ]; then shift; stages="$*"; break; fi
  sets+=(--sim "$1"); shift
done
cd "$(dirname "$0")/../.."
data=${MMX_DATA_DIR:-data}/probes/$name
read -r -a sizes <<< "${SIZES:-}"
.venv/bin/python -m mmx_bench data simulate --profile cpu --out "$data" --quiet "${sizes[@]}" "${sets[@]}"
seeds=${SEEDS:-0}
targets=$(for seed in $seeds; do for s in $stages; do echo "${MMX_RUNS_DIR:-$PWD/runs}/cpu-$name/seed$seed/$s.pt"; done; done)
make -j"${JOBS:-2}" MMX_THREADS=1 PROFILE=cpu DATA="$data" SEEDS="$seeds" $targets
MMX_RESULTS_DIR=${MMX_RESULTS_DIR:-results}/calibration .venv/bin/python -m mmx_bench fitness --profile cpu --data "$data" || true
