#!/usr/bin/env bash
# Install, then run the main job at a scale that finishes in minutes on 2 cores.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install.sh
export PREFECT_SERVER_ANALYTICS_ENABLED=false
STORE=${STORE:-runs/quickstart.zarr}
.venv/bin/mpc-factory solve-local --store "$STORE" --n-scenarios "${N_SCENARIOS:-16}" --seed 0
.venv/bin/python - "$STORE" <<'PY'
import sys, xarray as xr
ds = xr.open_zarr(sys.argv[1])
print(ds)
print("J* quantiles:", ds.cost.quantile([0.1, 0.5, 0.9]).values)
PY
