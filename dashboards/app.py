"""The Panel dashboard over the stores and sweep results under one root.

One app, five views in tabs (:mod:`dashboards.views`): Campaign, Controllers, Trajectory
explorer, Learning, Trade-off. :class:`FactoryDashboard` is one browser session's state:
a campaign, a results and a baselines selector (what :mod:`dashboards.catalog` finds
under the root), a Refresh button, and a periodic callback that re-reads the selected
campaign and re-renders only when its status or the listing changed (live progress of
a running campaign). Every view opens its Dataset lazily (``xr.open_zarr``) and reads
only what it draws, so a 100 000-scenario store opens as fast as a small one. A served
session draws a view when its tab is first opened (and again after a change), so the
first page waits for the campaign view only; the export draws them all.

:func:`export_html` writes the same views, rendered once, to one self-contained HTML
file (Bokeh's and Panel's JavaScript inline, figures embedded): no server needed.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib
import panel as pn
import xarray as xr

from dashboards import catalog
from dashboards.views import (
    CampaignView,
    CertificateView,
    ControllersView,
    DeployableView,
    ExplorerView,
    LearningView,
    TradeoffView,
)
from figures import data
from storage.baselines import baselines_url, open_baselines
from storage.integrity import cheap_damage
from storage.results import open_results

# A server has no display; pyplot (if Panel loads it) picks its backend at the first figure, after this.
matplotlib.use("Agg")

#: How often a session checks its store for changes (milliseconds).
REFRESH_PERIOD_MS = 5_000
TAB_NAMES = ("Campaign", "Controllers", "Trajectory explorer", "Learning", "Trade-off")
#: Which campaign a session opens on when none is asked for: the training campaign.
FIRST_CHOICE = "train"


def _default(names: list[str], preferred: str | None, field: str, first_choice: str | None = None) -> str | None:
    if preferred is not None:
        if preferred not in names:
            raise ValueError(f"{field}: {preferred!r} is not among those found under the root: {names}")
        return preferred
    if first_choice is not None:
        chosen = [n for n in names if catalog.campaign_name(n) == first_choice]
        if chosen:
            return chosen[0]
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
        baselines: str | None = None,
    ):
        self.root = catalog.store_root(root)
        self.refresh_period_ms = refresh_period_ms
        self.static = static_export
        self._fingerprint: str | None = None
        self._ds = None
        self._results = None
        self._stale: set[str] = set()
        self._problems: dict[str, str] = {}
        self._listed: list[str] | None = None
        self._updating = False
        self._listing = catalog.listing(self.root)
        self._make_selectors(store, results, baselines)
        self.campaign = CampaignView(static_export)
        self.explorer = ExplorerView(static_export)
        self.learning = LearningView(static_export)
        self.tradeoff = TradeoffView(static_export)
        self.controllers = ControllersView(static_export)
        self.certificates = CertificateView(static_export)
        self.deployables = DeployableView(static_export)
        self.title = self.campaign.title  # the campaign's heading, as before
        self.message = pn.pane.Markdown("", sizing_mode="stretch_width")
        self.unusable = pn.pane.Markdown("", sizing_mode="stretch_width")  # stores it cannot show, and why
        self.results_message = pn.pane.Markdown("", sizing_mode="stretch_width")
        self.views = pn.Column(self.campaign.layout, name="Campaign")
        self._make_tabs()
        self._watch()
        self.layout = pn.Column(
            "# mpc-data-factory",
            self._header(),
            pn.pane.Markdown(f"Store root: `{self.root}`"),
            self.unusable,
            self.tabs,
            sizing_mode="stretch_width",
        )
        self.refresh(force=True)
        self.show_results()

    def _make_selectors(self, store: str | None, results: str | None, baselines: str | None) -> None:
        stores, found, stages = self._listing
        self.selector = pn.widgets.Select(
            label="Campaign", options=stores, value=_default(stores, store, "store", FIRST_CHOICE), width=320
        )
        self.results_selector = pn.widgets.Select(
            label="Sweep results", options=found, value=_default(found, results, "results"), width=320
        )
        self.baselines_selector = pn.widgets.Select(
            label="Baselines", options=stages, value=_default(stages, baselines, "baselines"), width=320
        )
        self.refresh_button = pn.widgets.Button(label="Refresh", button_type="primary", width=100, align="end")

    def _make_tabs(self) -> None:
        # A served session renders a tab when it is opened; the export renders them all.
        self.tabs = pn.Tabs(
            pn.Column(self.message, self.views, name="Campaign", sizing_mode="stretch_width"),
            pn.Column(
                self.deployables.layout,
                self.controllers.layout,
                self.certificates.layout,
                name="Controllers",
                sizing_mode="stretch_width",
            ),
            pn.Column(self.explorer.layout, name="Trajectory explorer", sizing_mode="stretch_width"),
            pn.Column(self.results_message, self.learning.layout, name="Learning", sizing_mode="stretch_width"),
            pn.Column(self.tradeoff.layout, name="Trade-off", sizing_mode="stretch_width"),
            dynamic=not self.static,
            sizing_mode="stretch_width",
        )

    def _watch(self) -> None:
        self.selector.param.watch(self._on_select, "value")
        self.results_selector.param.watch(lambda _e: self.show_results(), "value")
        self.baselines_selector.param.watch(lambda _e: self.show_results(), "value")
        self.tabs.param.watch(lambda _e: self._render_stale(), "active")
        self.refresh_button.on_click(lambda _event: self.refresh(force=True))

    def _header(self):
        if self.static:
            return pn.pane.Markdown(
                f"Static export of `{self.root}`: campaign `{self.selector.value}`, "
                f"sweep results `{self.results_selector.value}`, baselines `{self.baselines_selector.value}`."
            )
        return pn.Row(self.selector, self.results_selector, self.baselines_selector, self.refresh_button)

    # -- drawing a view when its tab is open --------------------------------------

    def _active_view(self) -> str:
        return TAB_NAMES[self.tabs.active]

    def _render_stale(self) -> None:
        """Draw what changed of the open tab (every view's, in an export)."""
        names = set(self._stale) if self.static else {self._active_view()} & self._stale
        if not names:
            return
        with pn.io.hold():
            for name in [n for n in TAB_NAMES if n in names]:
                self._stale.discard(name)
                self._render(name)

    def _render(self, name: str) -> None:
        if name in ("Campaign", "Trajectory explorer") and self._ds is not None:
            try:
                if name == "Campaign":
                    self.campaign.show(self._ds, self.selector.value)
                else:
                    self.explorer.show(self._ds, self.selector.value)
            except Exception as error:  # noqa: BLE001 - this store is not shown, the app goes on
                self._fingerprint = None
                self._say(
                    f"**Cannot show {self.selector.value}:** {' '.join(str(error).split())}" + self._damage_lines()
                )
        elif name == "Learning" and self._results is not None:
            results, directory, label = self._results
            self.learning.show(results, data.load_records(directory), label)
        elif name == "Trade-off" and self._results is not None:
            results, _directory, label = self._results
            self.tradeoff.show(results, label)
        elif name == "Controllers":
            self._render_controllers()

    def _render_certificates(self) -> None:
        """Every certify run's certificate under the root, below the controllers."""
        documents = {}
        for name in catalog.list_certificates(self.root):
            try:
                documents[name] = catalog.read_certificate(catalog.join(self.root, name))
            except (OSError, ValueError) as error:
                self.certificates.say(f"**Cannot read {name}/certificate.json:** {error}")
                return
        self.certificates.show(documents)

    def _render_deployables(self) -> None:
        """Every reproduce run's deployable controller under the root, above the rest."""
        summaries = {}
        for name in catalog.list_deployables(self.root):
            try:
                summaries[name] = catalog.read_deployable(catalog.join(self.root, name))
            except (OSError, ValueError) as error:
                self.deployables.say(f"**Cannot read {name}/deployable.json:** {error}")
                return
        self.deployables.show(summaries)

    def _render_controllers(self) -> None:
        self._render_deployables()
        self._render_certificates()
        name = self.baselines_selector.value
        if name:
            try:
                baselines = open_baselines(baselines_url(catalog.join(self.root, name)))
                self.controllers.show(baselines, name)
            except (FileNotFoundError, ValueError, KeyError) as error:
                self.controllers.say(f"**Cannot read {name}/baselines.zarr:** {error}")
            return
        if self._results is None:
            self.controllers.say(
                f"No baselines stage (`baselines.zarr`) and no sweep results under `{self.root}` yet: "
                "run `mpc-factory reproduce --baselines`."
            )
            return
        results, _directory, label = self._results
        grid = data.grid(results)
        cell = {dim: values[-1] if dim == "m" else values[0] for dim, values in grid.items()}
        self.controllers.show_sweep(results, cell, label)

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
        listing = catalog.listing(self.root)
        found = listing[0]
        if listing[1:] != self._listing[1:]:
            self._listing = listing
            self._update_result_selectors(listing[1], listing[2])
        if found != self._listed or force:
            self._listed = found
            self._list_problems(found)
        names = [name for name in found if name not in self._problems]
        if names != list(self.selector.options):
            self._update_store_selector(names)
            force = True
        try:
            ds = self._open_selected()
            if ds is not None:
                ds = data.with_small_loaded(ds)
        except Exception as error:  # noqa: BLE001 - a damaged store: say so, with what check would report
            self._fingerprint = None
            self._say(f"**Cannot read {self.selector.value}:** {' '.join(str(error).split())}" + self._damage_lines())
            return True
        fingerprint = catalog.fingerprint(names, ds)
        if not force and fingerprint == self._fingerprint:
            return False
        self._fingerprint = fingerprint
        if ds is None:
            self._say(
                f"No campaign store under `{self.root}` that can be shown (see the list above)."
                if self._problems
                else f"No campaign store (`*.zarr`) under `{self.root}` yet."
            )
            return True
        self.message.object = ""
        self.views.visible = True
        self._ds = ds
        self.campaign.warn(cheap_damage(catalog.join(self.root, self.selector.value)))
        self._stale |= {"Campaign", "Trajectory explorer"}
        self._render_stale()
        return True

    def _update_result_selectors(self, results: list[str], stages: list[str]) -> None:
        for selector, found_here in ((self.results_selector, results), (self.baselines_selector, stages)):
            if found_here != list(selector.options):
                current = selector.value
                selector.options = found_here
                selector.value = current if current in found_here else (found_here[0] if found_here else None)

    def _list_problems(self, found: list[str]) -> None:
        """One store it cannot use is listed with its reason; the others stay usable."""
        self._problems = {
            name: problem
            for name in found
            if (problem := catalog.store_problem(catalog.join(self.root, name))) is not None
        }
        self.unusable.object = (
            "**Stores that cannot be shown:**\n\n"
            + "\n".join(f"- `{name}`: {problem}" for name, problem in self._problems.items())
            if self._problems
            else ""
        )

    def _update_store_selector(self, names: list[str]) -> None:
        current = self.selector.value
        self._updating = True
        try:
            self.selector.options = names
            self.selector.value = current if current in names else (names[0] if names else None)
        finally:
            self._updating = False

    def _damage_lines(self) -> str:
        try:
            found = cheap_damage(catalog.join(self.root, self.selector.value))
        except Exception:  # noqa: BLE001 - the error above already says what is wrong
            return ""
        return "".join(f"\n- {line}" for line in found) if found else ""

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
        self._results = None
        self._stale.add("Controllers")
        name = self.results_selector.value
        if not name:
            text = (
                f"No sweep results (a directory holding `sweep.zarr`) under `{self.root}` yet: "
                "run `mpc-factory reproduce` or the sweep flow."
            )
            self.learning.say(text)
            self.tradeoff.say(text)
            self._render_stale()
            return
        directory = catalog.join(self.root, name)
        try:
            results = open_results(directory)
        except (FileNotFoundError, ValueError, KeyError) as error:
            self.learning.say(f"**Cannot read {name}:** {error}")
            self.tradeoff.say(f"**Cannot read {name}:** {error}")
            self._render_stale()
            return
        self._results = (results, directory, name)
        self._stale |= {"Learning", "Trade-off"}
        self._render_stale()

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
    # Frozen: each assignment would otherwise recompute the document's whole model graph
    # (22 of the export's 31 s on a reproduce's output); the graph is recomputed once, after.
    with doc.models.freeze():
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


def export_html(
    path,
    store_root: str | None = None,
    *,
    store: str | None = None,
    results: str | None = None,
    baselines: str | None = None,
) -> Path:
    """Write every view of the dashboard over ``store_root`` to one self-contained HTML
    file: the campaign ``store``, the sweep ``results`` and the ``baselines`` stage
    (relative names; default the training campaign, else the first found), widgets at
    their defaults. No request leaves the page: scripts and
    stylesheets are inline, figures embedded."""
    from bokeh.document import Document
    from bokeh.resources import INLINE
    from panel.io.model import add_to_doc
    from pyviz_comms import Comm

    dashboard = FactoryDashboard(store_root, 0, static_export=True, store=store, results=results, baselines=baselines)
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
