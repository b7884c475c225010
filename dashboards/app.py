"""The Panel dashboard over the trajectory stores.

Two layers, so the numbers can be tested without a browser:

* small pure functions over an xarray Dataset opened with
  :meth:`storage.store.TrajectoryStore.dataset` (or ``xr.open_zarr``): status counts
  decoded from the CF flags, the solved fraction, the empirical CDF and quantiles of
  ``solve_time``, the optimal inputs, the parameter ratios ``w / w_nominal`` and the
  scenarios whose trajectories are drawn;
* views built from them (matplotlib figures on the Agg canvas, no pyplot, wrapped in
  ``pn.pane.Matplotlib``) and :class:`CampaignDashboard`, one per browser session,
  which lists the stores (directories ending in ``.zarr``) under the store root and
  re-reads the selected one on its refresh button and on a periodic callback that
  re-renders only when the store's status or the store listing changed.

The store root is ``$MPC_FACTORY_STORE_ROOT`` (``storage.settings.STORE_ROOT_ENV``),
``runs/`` when unset; any fsspec URL works.
"""

from __future__ import annotations

import hashlib
import json
import os

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import panel as pn  # noqa: E402
import xarray as xr  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from storage.settings import STORE_ROOT_ENV  # noqa: E402
from storage import schema  # noqa: E402

DEFAULT_STORE_ROOT = "runs/"
#: How often a session checks its store for changes (milliseconds).
REFRESH_PERIOD_MS = 5_000
#: Trajectories drawn in the trajectory plot.
N_TRAJECTORIES = 5
#: At most this many solved scenarios feed the input histogram (the first ones).
MAX_INPUT_SCENARIOS = 2_000
SOLVE_TIME_QUANTILES = (0.1, 0.5, 0.9, 1.0)


# --------------------------------------------------------------------------- stores


def store_root(store_root: str | None = None) -> str:
    """The given root, else ``$MPC_FACTORY_STORE_ROOT``, else ``runs/``."""
    if store_root:
        return str(store_root)
    return os.environ.get(STORE_ROOT_ENV) or DEFAULT_STORE_ROOT


def list_stores(root: str) -> list[str]:
    """Names of the directories ending in ``.zarr`` directly under ``root``, sorted.

    A missing root lists nothing. ``root`` may be an fsspec URL."""
    from fsspec.core import url_to_fs

    fs, path = url_to_fs(str(root))
    try:
        entries = fs.ls(path, detail=True)
    except (FileNotFoundError, NotADirectoryError):
        return []
    names = []
    for entry in entries:
        name = entry["name"].rstrip("/").rsplit("/", 1)[-1]
        if entry.get("type") == "directory" and name.endswith(".zarr"):
            names.append(name)
    return sorted(names)


def store_url(root: str, name: str) -> str:
    return str(root).rstrip("/") + "/" + name


def campaign_name(store_name: str) -> str:
    """``runs/demo.zarr`` -> ``demo``."""
    base = str(store_name).rstrip("/").rsplit("/", 1)[-1]
    return base[: -len(".zarr")] if base.endswith(".zarr") else base


def open_campaign(url: str) -> xr.Dataset:
    from storage.store import TrajectoryStore

    return TrajectoryStore(url).dataset()


# --------------------------------------------------------------------------- numbers


def campaign_config(ds: xr.Dataset) -> dict:
    """The campaign config stored as JSON in the attribute ``campaign_config``."""
    return json.loads(ds.attrs["campaign_config"])


def status_meanings(ds: xr.Dataset) -> dict[int, str]:
    """Code -> meaning, decoded from the CF ``flag_values`` / ``flag_meanings``."""
    attrs = ds["status"].attrs
    values = np.atleast_1d(np.asarray(attrs["flag_values"])).tolist()
    meanings = str(attrs["flag_meanings"]).split()
    if len(values) != len(meanings):
        raise ValueError(
            f"status: {len(values)} flag_values but {len(meanings)} flag_meanings"
        )
    return {int(v): m for v, m in zip(values, meanings)}


def status_counts(ds: xr.Dataset) -> dict[str, int]:
    """Scenarios per status meaning, every meaning listed (zeros included), in code order.

    Codes outside the flags are counted as ``unknown`` (only listed when present)."""
    status = np.asarray(ds["status"].values)
    meanings = status_meanings(ds)
    counts = {meaning: int(np.sum(status == code)) for code, meaning in sorted(meanings.items())}
    unknown = int(np.sum(~np.isin(status, list(meanings))))
    if unknown:
        counts["unknown"] = unknown
    return counts


def solved_fraction(counts: dict[str, int]) -> float:
    """(solved + solved_on_fallback) / all scenarios; 0 for an empty campaign."""
    total = sum(counts.values())
    solved = sum(counts.get(name, 0) for name in ("solved", "solved_on_fallback"))
    return solved / total if total else 0.0


def _solved_mask(ds: xr.Dataset) -> np.ndarray:
    return np.isin(np.asarray(ds["status"].values), schema.SOLVED_CODES)


def solved_scenarios(ds: xr.Dataset) -> np.ndarray:
    """Ids of the solved scenarios (solved or solved on fallback), in order."""
    return np.asarray(ds["scenario"].values)[_solved_mask(ds)]


def solve_times(ds: xr.Dataset) -> np.ndarray:
    """Wall seconds of every attempted scenario (finite ``solve_time``), sorted."""
    attempted = np.asarray(ds["status"].values) != schema.PENDING
    times = np.asarray(ds["solve_time"].values, dtype=float)[attempted]
    return np.sort(times[np.isfinite(times)])


def solve_time_ecdf(ds: xr.Dataset) -> tuple[np.ndarray, np.ndarray]:
    """Empirical CDF of the solve times: sorted times and the fraction <= each."""
    times = solve_times(ds)
    return times, np.arange(1, times.size + 1) / max(times.size, 1)


def solve_time_quantiles(
    ds: xr.Dataset, q: tuple[float, ...] = SOLVE_TIME_QUANTILES
) -> dict[float, float]:
    """Quantiles of the solve times (NaN when nothing was attempted)."""
    times = solve_times(ds)
    if times.size == 0:
        return {float(p): float("nan") for p in q}
    return {float(p): float(v) for p, v in zip(q, np.quantile(times, q))}


def input_samples(ds: xr.Dataset, max_scenarios: int = MAX_INPUT_SCENARIOS) -> dict[str, np.ndarray]:
    """Finite optimal inputs of the first ``max_scenarios`` solved scenarios, per input
    name (the NaN at the last time is dropped)."""
    ids = solved_scenarios(ds)[:max_scenarios]
    names = [str(n) for n in ds["input"].values]
    if ids.size == 0:
        return {name: np.empty(0) for name in names}
    u = np.asarray(ds["u"].sel(scenario=ids).transpose("scenario", "time", "input").values)
    result = {}
    for j, name in enumerate(names):
        values = u[:, :, j].ravel()
        result[name] = values[np.isfinite(values)]
    return result


def w_nominal(ds: xr.Dataset) -> np.ndarray:
    from control.model import get_model

    return np.asarray(get_model(ds.attrs["model"]).w_nominal, dtype=float)


def parameter_ratios(ds: xr.Dataset) -> xr.DataArray:
    """``w / w_nominal`` per (scenario, param): the sampled dispersion, 1 at nominal."""
    nominal = xr.DataArray(w_nominal(ds), dims="param", coords={"param": ds["param"].values})
    ratios = ds["w"].load() / nominal
    ratios.name = "w_ratio"
    ratios.attrs = {"long_name": "sampled parameter / nominal parameter"}
    return ratios


def ratio_summary(ratios: xr.DataArray) -> dict[str, dict[str, float]]:
    """Per parameter: mean, std (population), min, p5, median, p95, max of the ratios."""
    summary = {}
    for name in ratios["param"].values:
        values = np.asarray(ratios.sel(param=name).values, dtype=float)
        values = values[np.isfinite(values)]
        if values.size == 0:
            continue
        p5, p50, p95 = np.quantile(values, (0.05, 0.5, 0.95))
        summary[str(name)] = {
            "mean": float(values.mean()),
            "std": float(values.std()),
            "min": float(values.min()),
            "p5": float(p5),
            "median": float(p50),
            "p95": float(p95),
            "max": float(values.max()),
        }
    return summary


def trajectory_scenarios(ds: xr.Dataset, n: int = N_TRAJECTORIES) -> np.ndarray:
    """The first ``n`` solved scenarios: those drawn in the trajectory plot."""
    return solved_scenarios(ds)[:n]


def store_fingerprint(names: list[str], ds: xr.Dataset | None) -> str:
    """Changes when the store listing or the selected store's status changes."""
    digest = hashlib.sha1("\n".join(names).encode())
    if ds is not None:
        digest.update(np.ascontiguousarray(np.asarray(ds["status"].values)).tobytes())
    return digest.hexdigest()


# --------------------------------------------------------------------------- figures


def _figure(rows: int = 1, height: float = 3.0) -> tuple[Figure, list]:
    fig = Figure(figsize=(6.0, height * rows), layout="constrained")
    axes = [fig.add_subplot(rows, 1, i + 1) for i in range(rows)]
    return fig, axes


def _empty(ax, text: str) -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, color="0.4")
    ax.set_xticks([])
    ax.set_yticks([])


def solve_time_figure(ds: xr.Dataset) -> Figure:
    fig, (ax,) = _figure()
    times, fraction = solve_time_ecdf(ds)
    if times.size == 0:
        _empty(ax, "no scenario solved yet")
    else:
        ax.step(np.r_[0.0, times], np.r_[0.0, fraction], where="post")
        ax.set_xlim(left=0.0)
        ax.set_ylim(0.0, 1.02)
        ax.grid(alpha=0.3)
    ax.set_xlabel("solve time [s]")
    ax.set_ylabel("fraction of attempted scenarios")
    ax.set_title(f"cumulative histogram of solve_time ({times.size} scenarios)")
    return fig


def input_figure(ds: xr.Dataset, bins: int = 30) -> Figure:
    samples = input_samples(ds)
    fig, axes = _figure(rows=len(samples), height=2.6)
    n_used = min(solved_scenarios(ds).size, MAX_INPUT_SCENARIOS)
    for ax, (name, values) in zip(axes, samples.items()):
        if values.size == 0:
            _empty(ax, "no scenario solved yet")
        else:
            ax.hist(values, bins=bins, color="tab:orange")
            ax.set_ylabel("count")
        ax.set_xlabel(f"optimal input {name}")
    axes[0].set_title(f"histogram of optimal inputs u ({n_used} solved scenarios)")
    return fig


def dispersion_figure(ds: xr.Dataset) -> Figure:
    ratios = parameter_ratios(ds)
    names = [str(n) for n in ratios["param"].values]
    fig, (ax,) = _figure()
    data = [np.asarray(ratios.sel(param=n).values, dtype=float) for n in names]
    ax.boxplot(data, tick_labels=names, whis=(5, 95))
    ax.axhline(1.0, color="0.5", linestyle="--", linewidth=1)
    ax.set_ylabel("w / w_nominal")
    ax.set_title(f"parameter dispersion ({ratios.sizes['scenario']} scenarios)")
    ax.grid(alpha=0.3, axis="y")
    return fig


def trajectory_figure(ds: xr.Dataset, n: int = N_TRAJECTORIES) -> Figure:
    ids = trajectory_scenarios(ds, n)
    outputs = [str(v) for v in ds["output"].values]
    inputs = [str(v) for v in ds["input"].values]
    fig, axes = _figure(rows=len(outputs) + len(inputs), height=2.3)
    time = np.asarray(ds["time"].values)
    if ids.size:
        y = ds["y"].sel(scenario=ids).transpose("scenario", "time", "output").values
        u = ds["u"].sel(scenario=ids).transpose("scenario", "time", "input").values
    for row, name in enumerate(outputs + inputs):
        ax = axes[row]
        if ids.size == 0:
            _empty(ax, "no scenario solved yet")
        elif row < len(outputs):
            for i, sid in enumerate(ids):
                ax.plot(time, y[i, :, row], label=f"scenario {sid}")
        else:
            for i, sid in enumerate(ids):
                ax.step(time, u[i, :, row - len(outputs)], where="post", label=f"scenario {sid}")
        kind = "y" if row < len(outputs) else "u"
        ax.set_ylabel(f"{kind}: {name}")
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("time")
    if ids.size:
        axes[0].legend(fontsize="small", loc="best")
    axes[0].set_title(f"optimal trajectories of {ids.size} solved scenarios")
    return fig


# --------------------------------------------------------------------------- markdown


def status_markdown(counts: dict[str, int]) -> str:
    total = sum(counts.values())
    rows = "\n".join(f"| {name} | {count} |" for name, count in counts.items())
    return f"| status | scenarios |\n|---|---|\n{rows}\n| **total** | **{total}** |"


def progress_text(counts: dict[str, int]) -> str:
    total = sum(counts.values())
    solved = sum(counts.get(name, 0) for name in ("solved", "solved_on_fallback"))
    return f"**{solved} / {total} solved ({100 * solved_fraction(counts):.0f} %)**"


def config_markdown(ds: xr.Dataset) -> str:
    return "```json\n" + json.dumps(campaign_config(ds), indent=2, sort_keys=True) + "\n```"


def quantiles_markdown(ds: xr.Dataset) -> str:
    q = solve_time_quantiles(ds)
    head = " | ".join("max" if p == 1.0 else f"p{100 * p:g}" for p in q)
    values = " | ".join(f"{v:.3g} s" for v in q.values())
    return f"| {head} |\n|{'---|' * len(q)}\n| {values} |"


def ratio_markdown(ratios: xr.DataArray) -> str:
    summary = ratio_summary(ratios)
    stats = ("mean", "std", "min", "p5", "median", "p95", "max")
    rows = "\n".join(
        f"| {name} | " + " | ".join(f"{s[k]:.3g}" for k in stats) + " |"
        for name, s in summary.items()
    )
    return f"| param | {' | '.join(stats)} |\n|{'---|' * (len(stats) + 1)}\n{rows}"


# --------------------------------------------------------------------------- app


class CampaignDashboard:
    """One session's dashboard: a campaign selector and the views of the selected store."""

    def __init__(self, root: str | None = None, refresh_period_ms: int = REFRESH_PERIOD_MS):
        self.root = store_root(root)
        self.refresh_period_ms = refresh_period_ms
        self._fingerprint: str | None = None
        names = list_stores(self.root)
        self.selector = pn.widgets.Select(
            label="Campaign", options=names, value=names[0] if names else None, width=320
        )
        self.refresh_button = pn.widgets.Button(
            label="Refresh", color="primary", width=100, align="end"
        )
        self.title = pn.pane.Markdown("", sizing_mode="stretch_width")
        self.message = pn.pane.Markdown("", sizing_mode="stretch_width")
        self.progress = pn.indicators.Progress(value=0, max=100, width=320, bar_color="success")
        self.progress_label = pn.pane.Markdown("")
        self.counts = pn.pane.Markdown("", width=320)
        self.config = pn.pane.Markdown("", width=420)
        self.quantiles = pn.pane.Markdown("")
        self.ratios = pn.pane.Markdown("")
        mpl = dict(dpi=90, tight=False, format="png", sizing_mode="fixed")
        self.solve_time_plot = pn.pane.Matplotlib(None, **mpl)
        self.input_plot = pn.pane.Matplotlib(None, **mpl)
        self.dispersion_plot = pn.pane.Matplotlib(None, **mpl)
        self.trajectory_plot = pn.pane.Matplotlib(None, **mpl)
        self.views = pn.Column(
            pn.Row(
                pn.Column("### Status", self.progress_label, self.progress, self.counts),
                pn.Column("### Campaign config", self.config),
            ),
            pn.Row(
                pn.Column(self.solve_time_plot, self.quantiles),
                self.input_plot,
            ),
            pn.Row(
                pn.Column(self.dispersion_plot, self.ratios),
                self.trajectory_plot,
            ),
        )
        self._updating = False
        self.selector.param.watch(self._on_select, "value")
        self.refresh_button.on_click(lambda _event: self.refresh(force=True))
        self.layout = pn.Column(
            "# mpc-data-factory campaigns",
            pn.Row(self.selector, self.refresh_button),
            pn.pane.Markdown(f"Store root: `{self.root}`"),
            self.title,
            self.message,
            self.views,
            sizing_mode="stretch_width",
        )
        self.refresh(force=True)

    def _on_select(self, _event) -> None:
        if not self._updating:
            self.refresh(force=True)

    def _open_selected(self) -> xr.Dataset | None:
        if not self.selector.value:
            return None
        return open_campaign(store_url(self.root, self.selector.value))

    def refresh(self, force: bool = False) -> bool:
        """Re-list the stores and re-read the selected one; re-render when something
        changed (or ``force``). Returns whether the views were re-rendered."""
        names = list_stores(self.root)
        if names != list(self.selector.options):
            current = self.selector.value
            self._updating = True
            try:
                self.selector.options = names
                self.selector.value = current if current in names else (names[0] if names else None)
            finally:
                self._updating = False
            force = True
        try:
            ds = self._open_selected()
        except (FileNotFoundError, ValueError, KeyError) as error:
            self._fingerprint = None
            self._show_message(f"**Cannot read {self.selector.value}:** {error}")
            return True
        fingerprint = store_fingerprint(names, ds)
        if not force and fingerprint == self._fingerprint:
            return False
        self._fingerprint = fingerprint
        if ds is None:
            self._show_message(f"No campaign store (`*.zarr`) under `{self.root}` yet.")
            return True
        self.render(ds, self.selector.value)
        return True

    def _show_message(self, text: str) -> None:
        self.title.object = ""
        self.message.object = text
        self.views.visible = False

    def render(self, ds: xr.Dataset, name: str) -> None:
        counts = status_counts(ds)
        self.title.object = (
            f"## Campaign {campaign_name(name)}\n"
            f"model `{ds.attrs.get('model')}`, {ds.sizes['scenario']} scenarios, "
            f"horizon {ds.sizes['time'] - 1}, chunks of {ds.attrs.get('chunk_size')}"
        )
        self.message.object = ""
        self.progress.value = int(round(100 * solved_fraction(counts)))
        self.progress_label.object = progress_text(counts)
        self.counts.object = status_markdown(counts)
        self.config.object = config_markdown(ds)
        self.quantiles.object = quantiles_markdown(ds)
        self.ratios.object = ratio_markdown(parameter_ratios(ds))
        self.solve_time_plot.object = solve_time_figure(ds)
        self.input_plot.object = input_figure(ds)
        self.dispersion_plot.object = dispersion_figure(ds)
        self.trajectory_plot.object = trajectory_figure(ds)
        self.views.visible = True

    def start_periodic_refresh(self):
        return pn.state.add_periodic_callback(self.refresh, period=self.refresh_period_ms)


def create_app(store_root: str | None = None, refresh_period_ms: int = REFRESH_PERIOD_MS):
    """The servable layout of one session (``panel.serve`` calls it per session)."""
    dashboard = CampaignDashboard(store_root, refresh_period_ms)
    if pn.state.curdoc is not None and refresh_period_ms > 0:
        dashboard.start_periodic_refresh()
    return dashboard.layout
