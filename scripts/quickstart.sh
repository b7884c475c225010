#!/usr/bin/env bash
# Install, then run the main job (the paper's pipeline at quick scale: a few minutes
# on 2 cores) on embedded defaults: a temporary Prefect server and a local Dask cluster.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install.sh
export PREFECT_SERVER_ANALYTICS_ENABLED=false
OUT=${OUT:-runs/reproduce}
.venv/bin/mpc-factory reproduce --scale quick --out "$OUT"
.venv/bin/python - "$OUT/stores/train.zarr" <<'PY'
import sys, xarray as xr
ds = xr.open_zarr(sys.argv[1])          # any xarray user can do this
print(ds)
print("J* quantiles:", ds.cost.quantile([0.1, 0.5, 0.9]).values)
PY
