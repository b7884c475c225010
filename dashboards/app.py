"""The Panel dashboard over the stores and sweep results under one root.

One app, four views in tabs (:mod:`dashboards.views`): Campaign, Trajectory explorer,
Learning, Trade-off. :class:`FactoryDashboard` is one browser session's state: a
campaign selector and a results selector (what :mod:`dashboards.catalog` finds under
the root), a Refresh button, and a periodic callback that re-reads the selected
campaign and re-renders only when its status or the listing changed (live progress of
a running campaign). Every view opens its Dataset lazily (``xr.open_zarr``) and reads
only what it draws, so a 100 000-scenario store opens as fast as a small one.

:func:`export_html` writes the same views, rendered once, to one self-contained HTML
file (Bokeh's and Panel's JavaScript inline, figures embedded): no server needed.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib
import panel as pn
import xarray as xr

from dashboards import catalog
from dashboards.views import CampaignView, ExplorerView, LearningView, TradeoffView
from figures import data

# A server has no display; pyplot (if Panel loads it) picks its backend at the first figure, after this.
matplotlib.use("Agg")

#: How often a session checks its store for changes (milliseconds).
REFRESH_PERIOD_MS = 5_000
TAB_NAMES = ("Campaign", "Trajectory explorer", "Learning", "Trade-off")


def _default(names: list[str], preferred: str | None, field: str) -> str | None:
    if preferred is not None:
        if preferred not in names:
            raise ValueError(f"{field}: {preferred!r} is not among those found under the root: {names}")
        return preferred
    return names[0] if names else None


class FactoryDashboard:
    """One session's dashboard (or, ``static_export=True``, one export's)."""

    def __init__(
        self,
        root: str | None = None,
        refresh_period_ms: int = REFRESH_PERIOD_MS,
        *,
        static_export: bool = False,
        store: str | None = None,
        results: str | None = None,
    ):
        self.root = catalog.store_root(root)
        self.refresh_period_ms = refresh_period_ms
        self.static = static_export
        self._fingerprint: str | None = None
        stores, found = catalog.list_stores(self.root), catalog.list_results(self.root)
        self.selector = pn.widgets.Select(
            label="Campaign", options=stores, value=_default(stores, store, "store"), width=320
        )
        self.results_selector = pn.widgets.Select(
            label="Sweep results", options=found, value=_default(found, results, "results"), width=320
        )
        self.refresh_button = pn.widgets.Button(label="Refresh", button_type="primary", width=100, align="end")
        self.campaign = CampaignView(static_export)
        self.explorer = ExplorerView(static_export)
        self.learning = LearningView(static_export)
        self.tradeoff = TradeoffView(static_export)
        self.title = self.campaign.title  # the campaign's heading, as before
        self.message = pn.pane.Markdown("", sizing_mode="stretch_width")
        self.results_message = pn.pane.Markdown("", sizing_mode="stretch_width")
        self.views = pn.Column(self.campaign.layout, name="Campaign")
        # A served session renders a tab when it is opened; the export renders them all.
        self.tabs = pn.Tabs(
            pn.Column(self.message, self.views, name="Campaign"),
            pn.Column(self.explorer.layout, name="Trajectory explorer"),
            pn.Column(self.results_message, self.learning.layout, name="Learning"),
            pn.Column(self.tradeoff.layout, name="Trade-off"),
            dynamic=not static_export,
        )
        self._updating = False
        self.selector.param.watch(self._on_select, "value")
        self.results_selector.param.watch(lambda _e: self.show_results(), "value")
        self.refresh_button.on_click(lambda _event: self.refresh(force=True))
        header = (
            pn.pane.Markdown(
                f"Static export of `{self.root}`: campaign `{self.selector.value}`, "
                f"sweep results `{self.results_selector.value}`."
            )
            if static_export
            else pn.Row(self.selector, self.results_selector, self.refresh_button)
        )
        self.layout = pn.Column(
            "# mpc-data-factory",
            header,
            pn.pane.Markdown(f"Store root: `{self.root}`"),
            self.tabs,
            sizing_mode="stretch_width",
        )
        self.refresh(force=True)
        self.show_results()

    # -- campaign -----------------------------------------------------------------

    def _on_select(self, _event) -> None:
        if not self._updating:
            self.refresh(force=True)

    def _open_selected(self) -> xr.Dataset | None:
        if not self.selector.value:
            return None
        return catalog.open_campaign(catalog.join(self.root, self.selector.value))

    def refresh(self, force: bool = False) -> bool:
        with pn.io.hold():
            return self._refresh(force)

    def _refresh(self, force: bool) -> bool:
        """Re-list the stores and re-read the selected one; re-render when something
        changed (or ``force``). Returns whether the views were re-rendered."""
        names = catalog.list_stores(self.root)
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
            if ds is not None:
                ds = data.with_small_loaded(ds)
        except (FileNotFoundError, ValueError, KeyError) as error:
            self._fingerprint = None
            self._say(f"**Cannot read {self.selector.value}:** {error}")
            return True
        fingerprint = catalog.fingerprint(names, ds)
        if not force and fingerprint == self._fingerprint:
            return False
        self._fingerprint = fingerprint
        if ds is None:
            self._say(f"No campaign store (`*.zarr`) under `{self.root}` yet.")
            return True
        self.message.object = ""
        self.views.visible = True
        self.campaign.show(ds, self.selector.value)
        self.explorer.show(ds, self.selector.value)
        return True

    def _say(self, text: str) -> None:
        self.campaign.title.object = ""
        self.message.object = text
        self.views.visible = False
        self.explorer.say(text)

    # -- results ------------------------------------------------------------------

    def show_results(self) -> None:
        with pn.io.hold():
            self._show_results()

    def _show_results(self) -> None:
        name = self.results_selector.value
        if not name:
            text = (
                f"No sweep results (a directory holding `sweep.zarr`) under `{self.root}` yet: "
                "run `mpc-factory reproduce` or the sweep flow."
            )
            self.learning.say(text)
            self.tradeoff.say(text)
            return
        directory = catalog.join(self.root, name)
        try:
            results = data.open_results(directory)
        except (FileNotFoundError, ValueError, KeyError) as error:
            self.learning.say(f"**Cannot read {name}:** {error}")
            self.tradeoff.say(f"**Cannot read {name}:** {error}")
            return
        self.learning.show(results, data.load_records(directory), name)
        self.tradeoff.show(results, name)

    def start_periodic_refresh(self):
        return pn.state.add_periodic_callback(self.refresh, period=self.refresh_period_ms)


def create_app(store_root: str | None = None, refresh_period_ms: int = REFRESH_PERIOD_MS):
    """The servable layout of one session (``panel.serve`` calls it per session)."""
    dashboard = FactoryDashboard(store_root, refresh_period_ms)
    if pn.state.curdoc is not None and refresh_period_ms > 0:
        dashboard.start_periodic_refresh()
    return dashboard.layout


def _inline_stylesheets(doc) -> None:
    """Replace the stylesheets Panel links from its CDN by their text from the installed
    package: an exported page must not need the network (Panel resolves them to URLs
    even when its JavaScript is inlined)."""
    from bokeh.models import ImportedStyleSheet, InlineStyleSheet
    from panel.io.resources import CDN_DIST, DIST_DIR

    inlined: dict[str, InlineStyleSheet] = {}
    for model in list(doc.models):
        sheets = getattr(model, "stylesheets", None)
        if not sheets:
            continue
        replaced = []
        for sheet in sheets:
            if isinstance(sheet, ImportedStyleSheet) and sheet.url.startswith(CDN_DIST):
                local = Path(DIST_DIR) / sheet.url[len(CDN_DIST) :].split("?", 1)[0]
                if not local.is_file():
                    raise FileNotFoundError(f"export: Panel's stylesheet {local} is missing; reinstall panel")
                if sheet.url not in inlined:
                    inlined[sheet.url] = InlineStyleSheet(css=local.read_text(encoding="utf-8"))
                sheet = inlined[sheet.url]
            replaced.append(sheet)
        model.stylesheets = replaced


def export_html(path, store_root: str | None = None, *, store: str | None = None, results: str | None = None) -> Path:
    """Write every view of the dashboard over ``store_root`` to one self-contained HTML
    file: the campaign ``store`` and the sweep ``results`` (relative names, default the
    first found), widgets at their defaults. No request leaves the page: scripts and
    stylesheets are inline, figures embedded."""
    from bokeh.document import Document
    from bokeh.resources import INLINE
    from panel.io.model import add_to_doc
    from pyviz_comms import Comm

    dashboard = FactoryDashboard(store_root, 0, static_export=True, store=store, results=results)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    doc = Document()
    add_to_doc(dashboard.layout.get_root(doc, Comm()), doc, True)
    _inline_stylesheets(doc)
    # Icons given as data URIs: the page template would link Panel's from its CDN.
    pn.io.save.save(
        doc,
        str(path),
        resources=INLINE,
        title="mpc-data-factory",
        template_variables={"app_favicon": "data:,", "apple_icon": "data:,"},
    )
    return path
