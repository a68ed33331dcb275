"""The HTML reports render in headless Chromium with their plots and make no external requests."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest
from PIL import Image, ImageStat
from planted_stores import PLANTED_CHECKPOINT, STAND_IN, add_run, add_sweep, fake_executor, open_store, spec

from libero_ivra.campaigns.baselines import accept, latest_runs
from libero_ivra.campaigns.nightly import load_config, night, write_night
from libero_ivra.report.compare import compare
from libero_ivra.report.sweep import sweep
from libero_ivra.report.writer import write_comparison, write_sweep
from libero_ivra.store import STORE_NAME

CHROMIUM = "/usr/bin/chromium"
#: Set to 1 to skip the browser tests on purpose (a machine without root for apt); CI keeps them on.
SKIP_BROWSER = "LIBERO_IVRA_SKIP_BROWSER"


def _chromium() -> str:
    path = shutil.which("chromium") or (CHROMIUM if Path(CHROMIUM).exists() else None)
    if path is None:
        missing = f"no `chromium` on PATH and no {CHROMIUM}"
        if os.environ.get(SKIP_BROWSER) == "1":
            pytest.skip(f"{SKIP_BROWSER}=1: the HTML pages are not rendered in a browser ({missing})")
        pytest.fail(f"the HTML report test renders the pages in Debian's chromium: {missing}. Install it with "
                    "`apt-get install -y chromium` (as root; `make test` does this when it is missing), or set "
                    f"{SKIP_BROWSER}=1 to skip this test on purpose")
    return path


def _run_chromium(tmp_path: Path, page: Path, *args: str) -> subprocess.CompletedProcess:
    profile = tmp_path / f"profile-{len(list(tmp_path.glob('profile-*')))}"
    cmd = [_chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
           "--disable-background-networking", "--disable-component-update", "--disable-sync",
           "--hide-scrollbars", f"--user-data-dir={profile}", *args, page.resolve().as_uri()]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    return done


def _links(html: str) -> list[tuple[str, str]]:
    return re.findall(r'\b(src|href)="([^"]*)"', html)


def _assert_self_contained(html: str, allowed_hrefs: set[str]) -> None:
    for attr, value in _links(html):
        if attr == "src":
            assert value.startswith("data:image/png;base64,"), value[:60]
        else:
            assert value in allowed_hrefs, value
        assert not value.startswith(("http:", "https:", "//")), value
    assert "<script" not in html and "<link" not in html and "@import" not in html and "url(" not in html


def _comparison_report(tmp_path: Path) -> tuple[Path, set[str]]:
    store = open_store(tmp_path / "runs")
    video = lambda k: f"videos/{k.suite}-{k.task_id}-{k.trial}.mp4" if k.task_id == 0 and k.trial < 2 else None  # noqa: E731
    pairs = []
    for suite, shift in (("goal", 2), ("spatial", -1)):
        a = add_run(store, spec(suite=suite, model="openvla", checkpoint=PLANTED_CHECKPOINT, tasks=(0, 1, 2),
                                trials=20),
                    lambda k: k.trial < 15 - 4 * k.task_id, video=video)
        b = add_run(store, spec(suite=suite, model="openvla", checkpoint=PLANTED_CHECKPOINT, tasks=(0, 1, 2), trials=20,
                                ivra=True),
                    lambda k, s=shift: k.trial != 0 and k.trial < 15 - 4 * k.task_id + 3 * (2 - k.task_id) + s,
                    video=video)
        pairs.append((a, b))
    html = write_comparison(tmp_path / "runs" / "report", tmp_path / "runs" / STORE_NAME, compare(store, pairs))
    store.close()
    videos = {f"../videos/{s}-0-{t}.mp4" for s in ("libero_goal", "libero_spatial") for t in (0, 1)}
    return html, videos


def test_comparison_html_renders_with_plots(tmp_path):
    html_path, videos = _comparison_report(tmp_path)
    html = html_path.read_text()
    _assert_self_contained(html, videos)
    assert {v for attr, v in _links(html) if attr == "href"} == videos  # each video linked
    for text in ("Wilson", "Newcombe", "McNemar", "published, not measured here", "79.2%", "84.7%",
                 "0123456789abcdef0123456789abcdef01234567", "NVIDIA H100", "mujoco", "spec hash"):
        assert text in html, text

    dom = _run_chromium(tmp_path, html_path, "--dump-dom").stdout
    images = re.findall(r'<img src="(data:image/png;base64,[^"]+)"', dom)
    assert len(images) == 3  # success per suite, and the per-task deltas of both suites
    assert all(len(uri) > 5000 for uri in images)

    shot = tmp_path / "comparison.png"
    _run_chromium(tmp_path, html_path, f"--screenshot={shot}", "--window-size=1280,1600")
    image = Image.open(shot).convert("L")
    assert image.size == (1280, 1600)
    stat = ImageStat.Stat(image)
    assert stat.stddev[0] > 20  # text, tables and plots, not a blank page
    assert len(image.getcolors(maxcolors=256 * 256) or range(256)) > 50


def test_liberoplus_per_dimension_table_renders(tmp_path):
    """A comparison on LIBERO-Plus suites: its per-dimension table, published rows marked, in the browser."""
    store = open_store(tmp_path / "runs")
    pairs = []
    for suite in ("goal_plus_camera", "goal_plus_noise"):
        common = dict(suite=suite, model="openvla", checkpoint=PLANTED_CHECKPOINT, tasks=(0, 1, 2, 3), trials=1)
        pairs.append((add_run(store, spec(**common), lambda k: k.task_id < 2),
                      add_run(store, spec(**common, ivra=True), lambda k: k.task_id < 3)))
    html_path = write_comparison(tmp_path / "runs" / "report", tmp_path / "runs" / STORE_NAME, compare(store, pairs))
    store.close()
    dom = _run_chromium(tmp_path, html_path, "--dump-dom").stdout
    table = dom[dom.index("LIBERO-Plus per dimension"):]
    table = table[:table.index("</table>")]
    headers = re.findall(r"<th>([^<]*)</th>", table)
    assert headers == ["", "camera", "noise (published unverified)"]
    assert "+25.0" in table and "4 of 1599 (0.3%)" in table and "4 of 1601 (0.2%)" in table
    assert "◆ OpenVLA-OFT (published, full protocol)" in table and "56.4% (not comparable: coverage 0.3%)" in table


def test_nightly_and_history_html_render(tmp_path):
    path = tmp_path / "nightly.toml"
    path.write_text(f'suites = ["goal"]\nmodels = ["{STAND_IN}"]\ntasks = [0, 1]\ntrials = 10\nmax_steps = 20\n')
    cfg = load_config(path, store=tmp_path / "store")
    night(cfg, fake_executor(lambda k: k.trial < 8))
    with open_store(cfg.store) as store:
        accept(cfg.store, store, latest_runs(store))
    report = night(cfg, fake_executor(lambda k: k.trial < 3))
    html_path = write_night(cfg.report, report)
    html = html_path.read_text()
    _assert_self_contained(html, {"history.html"})
    assert 'class="regressed"' in html
    history = cfg.report / "history.html"
    _assert_self_contained(history.read_text(), {"report.html"})

    dom = _run_chromium(tmp_path, html_path, "--dump-dom").stdout
    # baseline vs tonight, IVRA effect (success and deltas), per-task deltas of both configurations
    assert len(re.findall(r'<img src="data:image/png;base64,', dom)) == 5
    shot = tmp_path / "history.png"
    _run_chromium(tmp_path, history, f"--screenshot={shot}", "--window-size=1100,700")
    assert ImageStat.Stat(Image.open(shot).convert("L")).stddev[0] > 10


def test_sweep_html_renders_a_heatmap_per_suite(tmp_path):
    store = open_store(tmp_path / "runs")
    suites = []
    for suite, gain in (("goal", 10), ("spatial", 3)):
        cells = [(dict(ivra_lambda=lam, ivra_layers=(layer,)), lambda k, g=gain * (layer - 18): k.trial < 5 + g % 6)
                 for layer in (19, 20) for lam in (0.3, 0.7)]
        suites.append(add_sweep(store, cells, lambda k: k.trial < 5, suite=suite, trials=12))
    html_path = write_sweep(tmp_path / "runs" / "sweep", tmp_path / "runs" / STORE_NAME, sweep(store, suites))
    store.close()
    html = html_path.read_text()
    _assert_self_contained(html, set())
    for text in ("Holm", "Newcombe", "McNemar", "Multiple comparisons", "Detectable difference"):
        assert text in html, text

    dom = _run_chromium(tmp_path, html_path, "--dump-dom").stdout
    images = re.findall(r'<img src="(data:image/png;base64,[^"]+)"', dom)
    assert len(images) == 2 and all(len(uri) > 5000 for uri in images)  # one heatmap per suite
    shot = tmp_path / "sweep.png"
    _run_chromium(tmp_path, html_path, f"--screenshot={shot}", "--window-size=1100,1400")
    image = Image.open(shot).convert("RGB")
    assert ImageStat.Stat(image.convert("L")).stddev[0] > 20
    # the diverging colour scale: blue cells (gains) are drawn
    assert any(b > r + 60 for _, (r, g, b) in image.getcolors(maxcolors=1 << 20))
