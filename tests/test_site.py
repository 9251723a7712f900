"""The results site in a real browser: Debian's chromium, headless, driven by Playwright (which downloads no
browser of its own here). Every page loads from file:// with no console error, no failed request and no
request outside the site; its screenshot is not blank; its images decode; every link and image resolves;
the plots are there, and a table sorts."""

from __future__ import annotations

import html.parser
import io
import json
import re
import shutil
from pathlib import Path
from urllib.parse import unquote, urlparse

import numpy as np
import pytest

from cloudbench.runner import Cell, run_cells
from cloudbench.site import build_site

CHROMIUM = "/usr/bin/chromium"
# the flags a sandboxed root machine with a closed network needs (no background connections to Google)
FLAGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
         "--disable-component-update", "--disable-sync"]


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    """A real run's table and renders (slab, 24x24: svs at two slice counts and the ray marcher; svs on a second
    case, another field of view; a refused Mitsuba cell), shown as experiment fig4's page."""
    folder = tmp_path_factory.mktemp("results") / "fig4-quick"
    res = "camera.resolution=[24,24]"
    inside = "camera.position=[0.1,0.1,0.1]"
    cells = [Cell.make("slab", "svs", {"slices": n}, [res]) for n in (16, 64)]
    cells.append(Cell.make("slab", "raymarch", {"steps": 32}, [res]))
    # a second case: its rows are no alternative to the first case's, so it gets a Pareto front of its own
    cells.append(Cell.make("slab", "svs", {"slices": 32}, [res, "camera.fov=25.0"]))
    cells.append(Cell.make("slab", "mitsuba", {"spp": 4}, [res, inside], {"expected_refusal": "camera_in_medium"}))
    run_cells(cells, folder, warmup=0, frames=1, progress=False, image_dir=folder / "renders")
    (folder / "report.md").write_text("# a report\n\n| a | b |\n|---|---|\n| 1 | 2 |\n\n![figure](figure.png)\n")
    import matplotlib.image

    matplotlib.image.imsave(folder / "figure.png", np.linspace(0, 1, 48 * 64).reshape(48, 64), cmap="viridis")
    root = tmp_path_factory.mktemp("site")
    build_site({"fig4": folder}, root, quick=True)
    root.joinpath(".results").write_text(str(folder))  # where the table and renders are, for the checks
    return root


class _Refs(html.parser.HTMLParser):
    def __init__(self):
        super().__init__()
        self.refs: list[str] = []

    def handle_starttag(self, tag, attrs):
        for name, value in attrs:
            if name in ("href", "src") and value is not None:
                self.refs.append(value)


def _pages(root: Path, rows_pages: str = "all") -> list[Path]:
    """The index, each experiment's page, its rows pages (`rows_pages`: all, or each experiment's first: they are
    one template over different rows, and the browser check's time grows with pages) and the documentation pages
    (cloudbench.site.DOCS) where present."""
    from cloudbench.site import DOCS, ROWS_PAGES

    docs = [root / href for href, _ in DOCS]
    rows = sorted(root.glob(f"*/{ROWS_PAGES}"))
    if rows_pages == "first":
        rows = [p for p in rows if p == sorted(p.parent.glob(ROWS_PAGES))[0]]
    return [root / "index.html", *sorted(p for p in root.glob("*/index.html") if p not in docs),
            *rows, *(p for p in docs if p.is_file())]


def _check_links(root: Path) -> None:
    """Every href and src of every page is a file inside the site."""
    for page in _pages(root):
        parser = _Refs()
        parser.feed(page.read_text())
        assert parser.refs, page
        for ref in parser.refs:
            url = urlparse(ref)
            if url.scheme == "data":  # an image embedded in the page (the executed tutorial's plots)
                continue
            assert not url.scheme and not url.netloc, f"{page}: {ref} points outside the site"
            if not url.path:  # "#section": a place on this page
                continue
            target = (page.parent / unquote(url.path)).resolve()
            assert target.is_file(), f"{page}: {ref} does not resolve"
            assert root.resolve() in target.parents, f"{page}: {ref} leaves the site"


def test_every_link_and_image_resolves_inside_the_site(site):
    assert len(_pages(site)) == 2
    _check_links(site)


def test_rows_carry_their_own_images_and_the_refusal(site):
    import pandas as pd

    from cloudbench import imageio
    from cloudbench.scene import load_scene
    from cloudbench.site import _shrink

    folder = Path((site / ".results").read_text())
    table = pd.read_parquet(folder / "table.parquet")
    text = (site / "fig4" / "index.html").read_text()
    assert text.count('class="thumb"') == 4 * 3  # image, reference, difference for the four rendered rows
    assert "camera_in_medium" in text and "1 of 5 rows" in text
    parser = _Rows()
    parser.feed(text)
    rendered = table[table["status"] == "ok"]
    assert sorted(parser.images) == sorted(rendered["cell_key"])
    for key, srcs in parser.images.items():
        assert [Path(s).name for s in srcs[:1] + srcs[2:]] == [f"{key}.png", f"{key}-difference.png"], srcs
        # the image is that row's render: the thumbnail of renders/KEY, not another row's
        row = rendered[rendered["cell_key"] == key].iloc[0]
        scene = load_scene(row["scene"], json.loads(row["scene_overrides"]))
        render = folder / "renders" / key
        expected = _shrink(imageio.preview(scene, np.load(render / "radiance.npy"),
                                           np.load(render / "transmittance.npy")))
        import matplotlib.image

        shown = matplotlib.image.imread(site / "fig4" / srcs[0])[..., :3]
        assert np.abs(shown - expected).max() <= 1.0 / 255 + 1e-6, key


class _Rows(html.parser.HTMLParser):
    """The rows table's image sources per row key (tr data-key)."""

    def __init__(self):
        super().__init__()
        self.key, self.images = None, {}

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "tr" and a.get("data-key"):
            self.key = a["data-key"]
        elif tag == "img" and a.get("class") == "thumb" and self.key:
            self.images.setdefault(self.key, []).append(a["src"])


def test_difference_map_is_drawn_at_the_stated_scale():
    from cloudbench.site import DIFF_SCALE, difference_map

    reference = np.zeros((2, 3, 3))
    reference[0, 0] = 1.0  # peak luminance 1
    image = reference.copy()
    image[0, 1] = DIFF_SCALE  # +DIFF_SCALE of the peak: pure red
    image[0, 2] = -DIFF_SCALE / 2  # half of it below: half way to blue
    image[1, 0] = 5.0 * DIFF_SCALE  # beyond the scale: clipped red
    image[1, 1] = np.nan  # not finite: black
    d = difference_map(image, reference)
    np.testing.assert_allclose(d[0, 0], [1, 1, 1])
    np.testing.assert_allclose(d[0, 1], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(d[0, 2], [0.5, 0.5, 1], atol=1e-12)
    np.testing.assert_allclose(d[1, 0], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(d[1, 1], [0, 0, 0])


def test_text_from_tables_is_escaped():
    import pandas as pd

    from cloudbench.site import _provenance, _rows_table

    evil = '<script>window.PWNED=1</script>"'
    table = pd.DataFrame([{"scene": "slab", "method": "svs", "status": "refused", "refused_by": "svs",
                           "refusal": evil, "refusal_reason": evil, "param_note": evil, "commit": evil,
                           "scene_overrides": json.dumps([evil])}])
    for text in (_rows_table(table, {}), _provenance(table)):
        assert "<script>" not in text and "&lt;script&gt;" in text


def _browser():
    if not Path(CHROMIUM).exists():
        pytest.fail(f"{CHROMIUM} is missing: bash setup.sh --browser installs Debian's chromium (test.sh does)")
    from playwright.sync_api import sync_playwright

    return sync_playwright()


def _not_blank(png: bytes) -> tuple[float, float]:
    """(share of pixels unlike the most common colour, standard deviation of the pixel values)."""
    import matplotlib.image

    img = matplotlib.image.imread(io.BytesIO(png), format="png")[..., :3]
    flat = (img.reshape(-1, 3) * 255).round().astype(np.int32)
    codes = flat[:, 0] * 65536 + flat[:, 1] * 256 + flat[:, 2]
    common = np.bincount(codes - codes.min()).argmax() + codes.min()
    return float(np.mean(codes != common)), float(img.std())


def _watched_page(browser):
    """A page that records console errors and warnings, script errors, failed requests, and every request."""
    page = browser.new_page(viewport={"width": 1280, "height": 900})
    problems, requests = [], []
    page.on("console", lambda m: problems.append(f"console {m.type}: {m.text}")
            if m.type in ("error", "warning") else None)
    page.on("pageerror", lambda e: problems.append(f"page error: {e}"))
    # a <video>'s first request is aborted by chromium itself once it has the metadata (it reads on by ranges):
    # not a failure here; whether every video loads and plays is `_check_videos`'s to say
    page.on("requestfailed", lambda r: None if (r.resource_type == "media" and r.failure == "net::ERR_ABORTED")
            else problems.append(f"failed: {r.url} ({r.failure})"))
    page.on("request", lambda r: requests.append(r.url))
    return page, problems, requests


# every figure's hover has these whatever the table's columns (the optional metrics come where they exist)
HOVER_ALWAYS = ["series", "method", "case", "parameters", "rel_l2", "commit", "renderer"]


def _check_in_browser(root: Path, hover: list[str] | None = None, only: list[Path] | None = None) -> None:
    """Each page from file:// (`only`: those of them): no console error or warning, no script error, no failed
    request, no request outside the site, every image decoded, a screenshot that is not blank, and each plot laid
    out."""
    with _browser() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
        try:
            for page_path in [p for p in _pages(root, rows_pages="first") if only is None or p in only]:
                page, problems, requests = _watched_page(browser)
                page.goto(page_path.as_uri(), wait_until="load")
                plots = page_path.read_text().count("data-root-id=")  # one per figure the page embeds
                if plots:  # BokehJS lays the plots out after load
                    page.wait_for_function(f"window.Bokeh && Bokeh.documents.length == 1 && "
                                           f"Object.keys(Bokeh.index).length >= {plots}", timeout=20000)
                page.wait_for_timeout(200)
                assert not problems, (page_path, problems)
                outside = [u for u in requests if not u.startswith(root.as_uri() + "/")]
                assert not outside, (page_path, outside)
                broken = page.evaluate("Array.from(document.images).filter(i => !i.complete || i.naturalWidth == 0)"
                                       ".map(i => i.src)")
                assert not broken, (page_path, broken)
                _check_videos(page, page_path)
                varied, std = _not_blank(page.screenshot())
                assert varied > 0.02 and std > 0.02, (page_path, varied, std)
                if plots:
                    assert page.evaluate("Bokeh.documents.length") == 1, page_path
                    assert page.evaluate("Bokeh.documents[0].roots().length") == plots, page_path
                    # and laid out: each figure's view exists, with a size on the page
                    sizes = page.evaluate("Object.values(Bokeh.index).map(v => [v.el.offsetWidth, "
                                          "v.el.offsetHeight])")
                    assert sum(w > 100 and h > 100 for w, h in sizes) == plots, (page_path, sizes)
                    for figure in _figures(page):
                        assert figure["scales"] == ["LogScale", "LogScale"], (page_path, figure)
                        assert figure["legend"] == "hide" and figure["hover_renderers"] > 0, (page_path, figure)
                        labels = [t[0] for t in figure["tooltips"]]
                        if hover is not None:
                            assert labels == hover, (page_path, labels)
                        assert [x for x in labels if x in HOVER_ALWAYS] == HOVER_ALWAYS, (page_path, labels)
                page.close()
        finally:
            browser.close()


def _check_videos(page, page_path) -> None:
    """Every <video> loads (readyState at least HAVE_CURRENT_DATA, a duration, no media error) and plays (its
    currentTime moves once played; muted, so headless chromium lets it start)."""
    count = page.evaluate("document.querySelectorAll('video').length")
    if not count:
        return
    try:
        page.wait_for_function("Array.from(document.querySelectorAll('video')).every(v => v.readyState >= 2 || "
                               "v.error)", timeout=20000)
    except Exception:
        pass  # the states below say which video did not load
    states = page.evaluate("Array.from(document.querySelectorAll('video')).map(v => ({src: v.currentSrc, ready: "
                           "v.readyState, duration: v.duration, error: v.error ? v.error.code : null}))")
    bad = [v for v in states if v["ready"] < 2 or not v["duration"] > 0 or v["error"] is not None]
    assert not bad, (page_path, bad)
    page.evaluate("Promise.all(Array.from(document.querySelectorAll('video')).map(v => v.play()))")
    page.wait_for_timeout(800)
    played = page.evaluate("Array.from(document.querySelectorAll('video')).map(v => v.currentTime)")
    assert all(t > 0 for t in played), (page_path, played)


HOVER = ["series", "method", "case", "parameters", "rel_l2", "rel_l2_cloud", "flip", "delta_e_mean", "frame_ms",
         "frame_ms_spread", "texture_fetches", "commit", "renderer"]


def _figures(page) -> list[dict]:
    """Per Bokeh figure on the page: its axis scales, legend click policy, hover tooltips and the renderers the
    hover is attached to, and the Pareto fronts' points (x, y) as drawn."""
    return page.evaluate("""() => Bokeh.documents[0].roots().map(f => {
        const tools = f.toolbar.tools, hover = tools.find(t => t.type === 'HoverTool');
        const legend = f.right.concat(f.center).find(m => m.type === 'Legend');
        const fronts = f.renderers.filter(r => r.name === 'pareto')
                        .map(r => [Array.from(r.data_source.data.x), Array.from(r.data_source.data.y)]);
        return {scales: [f.x_scale.type, f.y_scale.type], legend: legend ? legend.click_policy : null,
                tooltips: hover ? hover.tooltips : [], hover_renderers: hover ? hover.renderers.length : 0,
                fronts: fronts, title: f.title.text,
                variant_fronts: f.renderers.filter(r => r.name === 'variant_front').length,
                legend_items: legend ? legend.items.map(i => i.label.value) : [],
                points: f.renderers.filter(r => r.name === 'points').length};
    })""")


def test_pages_load_in_chromium_with_no_errors_and_nothing_outside(site):
    # frame time and fetches, each over the two cases
    assert (site / "fig4" / "index.html").read_text().count("data-root-id=") == 4
    _check_in_browser(site, HOVER)


def test_pareto_front_per_case_as_drawn(site):
    import pandas as pd

    from cloudbench import report

    table = pd.read_parquet(Path((site / ".results").read_text()) / "table.parquet")
    ok = report.ok_rows(table)  # with its variant column
    with _browser() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
        try:
            page = browser.new_page()
            page.goto((site / "fig4" / "index.html").as_uri())
            page.wait_for_function("window.Bokeh && Bokeh.documents.length == 1 && "
                                   "Object.keys(Bokeh.index).length >= 2", timeout=20000)
            figures = _figures(page)
        finally:
            browser.close()
    # small multiples: one figure per cost and case, each with that case's front from that case's rows only
    cases = dict(sorted(ok.groupby("scene_overrides")))  # a case's key: its overrides, a JSON list
    titles = {f"slab {' '.join(json.loads(k))}: rel_l2 against {cost}": (cost, g)
              for cost in ("frame_ms", "texture_fetches") for k, g in cases.items()}
    assert [f["title"] for f in figures] == list(titles)
    for figure in figures:
        cost, case = titles[figure["title"]]
        front = report.pareto_rows(case, cost=cost)
        assert figure["fronts"] == [[front[cost].tolist(), front["rel_l2"].tolist()]]
        assert figure["points"] == case["variant"].nunique()  # one scatter per series
        assert figure["legend_items"] == sorted(case["method"].unique()) + ["Pareto front"]
        # each series with more than one row draws its own front, in its method's colour
        assert figure["variant_fronts"] == int((case.groupby("variant").size() > 1).sum())


def test_a_case_figure_groups_its_legend_by_method_and_draws_each_series_front():
    """Two variants of one method share its legend entry and colour, each with its own marker and front."""
    import pandas as pd

    from cloudbench.site import _case_figure

    t = pd.DataFrame({"method": ["svs"] * 4 + ["behrens_ratering"],
                      "variant": ["svs", "svs", "svs (shadow 512)", "svs (shadow 512)", "behrens_ratering"],
                      "rel_l2": [0.02, 0.01, 0.03, 0.015, 0.005], "frame_ms": [10.0, 20.0, 8.0, 16.0, 40.0],
                      "scene": "cumulus", "scene_overrides": "[]"})
    methods = sorted(t["method"].unique())
    variants = {m: sorted(t.loc[t["method"] == m, "variant"].unique()) for m in methods}
    p = _case_figure(t, t.iloc[:0], "frame_ms", "ms", "title", methods, variants, [], small=True)
    assert [item.label.value for item in p.legend[0].items] == ["behrens_ratering", "svs", "Pareto front"]
    scatters = [r for r in p.renderers if r.name == "points"]
    assert len(scatters) == 3 and len({r.glyph.marker for r in scatters[1:]}) == 2  # svs's two variants
    assert len({r.glyph.fill_color for r in scatters[1:]}) == 1  # one colour per method
    assert sum(r.name == "variant_front" for r in p.renderers) == 2  # the two svs series with two rows each


def test_a_table_sorts_on_click(site):
    with _browser() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
        try:
            page = browser.new_page()
            page.goto((site / "fig4" / "index.html").as_uri())
            headers = page.evaluate("Array.from(document.querySelectorAll('table.sortable th'))"
                                    ".map(h => h.textContent)")

            def values(column):
                return page.evaluate(f"Array.from(document.querySelectorAll('table.sortable tbody tr'))"
                                     f".map(r => r.cells[{column}].getAttribute('data-value'))")

            # a numeric column whose text order is not its number order, so sorting as text would be caught
            column = next(i for i, h in enumerate(headers) if h in ("texture_fetches", "memory_bytes", "frame_ms")
                          and sorted(v for v in values(i) if v) != sorted((v for v in values(i) if v), key=float))
            page.locator("table.sortable th").nth(column).click()
            up = values(column)
            page.locator("table.sortable th").nth(column).click()
            down = values(column)
        finally:
            browser.close()
    numbers = [float(v) for v in up if v]
    assert len(numbers) == 4 and numbers == sorted(numbers)
    assert [float(v) for v in down if v] == sorted(numbers, reverse=True)
    assert up[-1] == "" and down[-1] == ""  # the refused row, which has no value, stays last


def _broken(site: Path, tmp_path: Path, name: str, change) -> Path:
    copy = tmp_path / name
    shutil.copytree(site, copy)
    page = copy / "fig4" / "index.html"
    page.write_text(change(page))
    return copy


@pytest.mark.parametrize("fault, match", [
    ("missing image", "does not resolve"),
    ("network script", "failed: https://cdn.example.invalid|outside"),
    ("script error", "page error"),
    ("blank page", r"\(PosixPath.*, 0\.0|Bokeh"),
])
def test_each_check_fails_on_its_fault(site, tmp_path, fault, match):
    """The checks above are real: a copy of the site with one fault fails on that fault."""

    def change(page: Path) -> str:
        text = page.read_text()
        if fault == "missing image":
            first = text[text.index('<img class="thumb" src="') + 24:].split('"')[0]
            (page.parent / first).unlink()
            return text
        if fault == "network script":
            return text.replace("</head>", '<script src="https://cdn.example.invalid/x.js"></script></head>', 1)
        if fault == "script error":
            return text.replace("</head>", "<script>undefinedFunction();</script></head>", 1)
        return '<!doctype html><html><head><meta charset="utf-8"></head><body></body></html>'

    broken = _broken(site, tmp_path, fault.replace(" ", "-"), change)
    faulty = [broken / "fig4" / "index.html"]  # the page with the fault (the others pass: test_pages_load_...)
    with pytest.raises(AssertionError, match=match):
        if fault == "missing image":
            _check_links(broken)
        else:
            _check_in_browser(broken, only=faulty)
    if fault == "missing image":  # the browser sees it too
        with pytest.raises(AssertionError, match="failed: file://"):
            _check_in_browser(broken, only=faulty)


def test_site_index_lists_the_experiment(site):
    text = (site / "index.html").read_text()
    assert 'href="fig4/index.html"' in text and "rows rendered, 1 refused" in text
    assert "Provenance" in text and "camera_in_medium" in text  # every page says where its rows came from


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture
def rebuildable(site, tmp_path):
    """A copy of the site and of the results it was built from, to rebuild with inputs taken away."""
    import pandas as pd

    results = tmp_path / "fig4-quick"
    shutil.copytree(Path((site / ".results").read_text()), results)
    root = tmp_path / "site"
    shutil.copytree(site, root)
    (root / ".results").unlink()
    return root, results, pd.read_parquet(results / "table.parquet")


@pytest.mark.parametrize("absent", ["renders", "reference cache", "report"])
def test_a_rebuild_keeps_what_it_cannot_rebuild(rebuildable, tmp_path, monkeypatch, absent):
    """Renders, references and a report absent on this machine (a fresh clone has no renders and no cache):
    the rebuilt site is the site as it was, byte for byte, with every row's images."""
    from cloudbench import refcache

    root, results, table = rebuildable
    before = _files(root)
    assert sum(name.startswith("fig4/img/") for name in before) == 4 * 2 + 2  # 4 rows' two, the 2 cases' references
    if absent == "renders":
        shutil.rmtree(results / "renders")
    elif absent == "reference cache":
        monkeypatch.setattr(refcache, "CACHE_DIR", tmp_path / "empty-cache")
    else:
        (results / "report.md").unlink()
    build_site({"fig4": results}, root, quick=True)
    after = _files(root)
    assert sorted(after) == sorted(before)
    assert [name for name in before if after[name] != before[name]] == []


def test_a_rebuild_drops_the_images_of_rows_gone_from_the_table(rebuildable):
    """Images go with their row (the table changed), not because a render is absent."""
    root, results, table = rebuildable
    shutil.rmtree(results / "renders")
    ok = table[table["status"] == "ok"]
    gone = ok[ok["scene_overrides"] == ok["scene_overrides"].mode()[0]]["cell_key"].iloc[0]  # its reference stays
    table[table["cell_key"] != gone].to_parquet(results / "table.parquet", index=False)
    before = _files(root)
    build_site({"fig4": results}, root, quick=True)
    after = _files(root)
    assert sorted(set(before) - set(after)) == [f"fig4/img/{gone}-difference.png", f"fig4/img/{gone}.png"]
    assert gone not in (root / "fig4" / "index.html").read_text()
    assert sum(name.startswith("fig4/img/") for name in after) == 3 * 2 + 2


def test_a_large_table_lists_its_rows_one_page_a_case(rebuildable, monkeypatch):
    """Over ROWS_INLINE rows, the page links one rows page a case: every row on exactly one of them, with its
    images; a rebuild without the renders keeps them (read from the rows pages), and back under the limit the
    rows pages go and the page lists its rows again, as it was."""
    from cloudbench import site as site_module

    root, results, table = rebuildable
    inline = _files(root)
    monkeypatch.setattr(site_module, "ROWS_INLINE", len(table) - 1)
    build_site({"fig4": results}, root, quick=True)
    pages = sorted((root / "fig4").glob(site_module.ROWS_PAGES))
    assert len(pages) == len(site_module._cases(table)) == 3  # slab, slab at another fov, the refused camera
    main = (root / "fig4" / "index.html").read_text()
    assert all(f'href="{p.name}"' in main for p in pages) and "data-key=" not in main
    keys = [k for p in pages for k in re.findall(r'<tr data-key="([^"]*)"', p.read_text())]
    assert sorted(keys) == sorted(table["cell_key"])
    assert sum(p.read_text().count('class="thumb"') for p in pages) == 4 * 3
    _check_links(root)
    split = _files(root)
    shutil.rmtree(results / "renders")
    (results / "report.md").unlink()  # the report is then the page's own, not read from a rows page
    build_site({"fig4": results}, root, quick=True)
    assert _files(root) == split
    monkeypatch.setattr(site_module, "ROWS_INLINE", len(table))
    build_site({"fig4": results}, root, quick=True)
    assert _files(root) == inline


COMMITTED = Path(__file__).resolve().parent.parent / "results" / "site"


class _TableRows(html.parser.HTMLParser):
    """The rows of a page's rows table (tr with a data-key) and the index's rows: experiment -> rows column."""

    def __init__(self):
        super().__init__()
        self.rows, self.keys, self.index, self._cells, self._in_td = 0, [], {}, None, False

    def handle_starttag(self, tag, attrs):
        if tag == "tr":
            self.rows += "data-key" in dict(attrs)
            self.keys += [dict(attrs)["data-key"]] if "data-key" in dict(attrs) else []
            self._cells = []
        elif tag == "td" and self._cells is not None:
            self._cells.append("")
            self._in_td = True

    def handle_data(self, data):
        if self._in_td:
            self._cells[-1] += data

    def handle_endtag(self, tag):
        if tag == "td":
            self._in_td = False
        elif tag == "tr" and self._cells and len(self._cells) >= 4:
            self.index[self._cells[0]] = self._cells[3]  # experiment, what, finding, rows, ...


def _check_one_page_per_table(site: Path, results: Path) -> None:
    """One page per stored table (results/NAME/table.parquet, the quick runs' aside: they have a site of their
    own), and no other; each page and the index's line for it show every row of its table."""
    import pandas as pd

    stored = {p.parent.name: p for p in sorted(results.glob("*/table.parquet"))
              if not p.parent.name.endswith(("-quick", "-quick-dask"))}
    from cloudbench.site import DOCS, ROWS_PAGES

    docs = {href.split("/")[0] for href, _ in DOCS if "/" in href}  # the API reference's folder: no table
    pages = {p.parent.name for p in site.glob("*/index.html")} - docs
    assert stored, f"no stored table under {results}"
    assert pages == set(stored), f"pages without a table: {sorted(pages - set(stored))}, tables without a page: " \
                                 f"{sorted(set(stored) - pages)}"
    index = _TableRows()
    index.feed((site / "index.html").read_text())
    for name, path in stored.items():
        n = len(pd.read_parquet(path))
        page = _TableRows()
        for shown in [site / name / "index.html", *sorted((site / name).glob(ROWS_PAGES))]:
            page.feed(shown.read_text())
        assert page.rows == n, f"{name}: the page shows {page.rows} rows, its table has {n}"
        keys = pd.read_parquet(path, columns=["cell_key"])["cell_key"].astype(str)
        assert sorted(page.keys) == sorted(keys), f"{name}: the rows shown are not the table's rows"
        assert index.index.get(name) == str(n), f"{name}: the index says {index.index.get(name)} rows, not {n}"


@pytest.mark.committed
def test_the_committed_site_passes_the_same_checks():
    """The site committed with the full runs (README links to it): one page per stored table with all its
    rows, every link resolves, every page loads clean in chromium."""
    assert (COMMITTED / "index.html").is_file(), "results/site/ is committed with the full runs"
    _check_one_page_per_table(COMMITTED, COMMITTED.parent)
    _check_links(COMMITTED)
    _check_in_browser(COMMITTED)


TRACKED_FILE_LIMIT = 5 * 10**6  # bytes: a larger file is refused where the repository is kept


@pytest.mark.committed
def test_every_tracked_file_is_under_the_tracked_file_limit():
    """The committed site and results grow with the runs (the suite's page was 8.1 MB with its rows inline)."""
    import subprocess

    repo = COMMITTED.parent.parent
    files = subprocess.run(["git", "ls-files", "-z"], cwd=repo, check=True, capture_output=True,
                           text=True).stdout.split("\0")
    sizes = {f: (repo / f).stat().st_size for f in files if f and (repo / f).is_file()}
    assert "results/site/suite/index.html" in sizes
    assert {k: v for k, v in sizes.items() if v >= TRACKED_FILE_LIMIT} == {}


@pytest.mark.parametrize("fault", ["page gone", "row gone", "index row count", "row twice on a rows page"])
def test_the_committed_site_check_fails_on_its_fault(tmp_path, fault):
    """The committed-site check is real: a copy of the committed site with one fault fails it."""
    import pandas as pd

    n = len(pd.read_parquet(COMMITTED.parent / "fig4" / "table.parquet"))
    match = {"page gone": "tables without a page: .'fig4'", "row gone": f"fig4: the page shows {n - 1} rows, its "
             f"table has {n}", "index row count": f"fig4: the index says {n - 1} rows, not {n}",
             "row twice on a rows page": "suite: the rows shown are not the table's rows"}[fault]
    site = tmp_path / "site"
    shutil.copytree(COMMITTED, site)
    results = tmp_path / "results"
    for table in COMMITTED.parent.glob("*/table.parquet"):
        (results / table.parent.name).mkdir(parents=True)
        shutil.copy(table, results / table.parent.name / "table.parquet")
    if fault == "page gone":  # the copy passes as it is (checked once: each check reads every page, 3 s)
        _check_one_page_per_table(site, results)
    page = site / "fig4" / "index.html"
    if fault == "page gone":
        shutil.rmtree(site / "fig4")
    elif fault == "row twice on a rows page":  # as many rows as the table, one of them shown twice
        rows_page = site / "suite" / "rows-01.html"
        text = rows_page.read_text()
        first = text.index("<tr data-key=")
        second = text.index("<tr data-key=", first + 1)
        end = text.index("</tr>", second) + len("</tr>")
        rows_page.write_text(text[:second] + text[first:text.index("</tr>", first) + len("</tr>")] + text[end:])
    elif fault == "row gone":
        text = page.read_text()
        start = text.index("<tr data-key=")
        page.write_text(text[:start] + text[text.index("</tr>", start) + len("</tr>"):])
    else:
        index = site / "index.html"
        text = index.read_text()
        line = text.index('<a href="fig4/index.html">')
        cell = text.index(f'<td class="num">{n}</td>', line)
        index.write_text(text[:cell] + f'<td class="num">{n - 1}</td>' + text[cell + len(f'<td class="num">{n}</td>'):])
    with pytest.raises(AssertionError, match=match):
        _check_one_page_per_table(site, results)


def test_a_video_that_does_not_load_or_play_fails_the_check(tmp_path):
    """The video check is real: an MP4 written the way the animation report writes it loads and plays in
    chromium; the same file cut short does not, and the check says which."""
    import imageio.v3 as iio

    frames = np.stack([np.full((16, 24, 3), 40 * i, np.uint8) for i in range(6)])
    iio.imwrite(tmp_path / "good.mp4", frames, extension=".mp4", fps=4, codec="libx264",
                pixelformat="yuv420p", output_params=["-movflags", "+faststart"], macro_block_size=1)
    (tmp_path / "bad.mp4").write_bytes((tmp_path / "good.mp4").read_bytes()[:300])
    with _browser() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
        try:
            for name in ("good", "bad"):
                html_path = tmp_path / f"{name}.html"
                html_path.write_text(f'<!doctype html><video src="{name}.mp4" muted loop></video>')
                page = browser.new_page()
                page.goto(html_path.as_uri(), wait_until="load")
                if name == "good":
                    _check_videos(page, html_path)
                else:
                    with pytest.raises(AssertionError, match="bad.mp4"):
                        _check_videos(page, html_path)
                page.close()
        finally:
            browser.close()
