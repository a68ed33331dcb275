"""The HTML pages come from the packaged Jinja2 templates with autoescaping: no string from a store,
a path or a label reaches a page as markup."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from planted_stores import STAND_IN, add_run, fake_executor, open_store

from libero_ivra.campaigns.nightly import load_config, night, write_night
from libero_ivra.report.compare import compare
from libero_ivra.report.render_html import TEMPLATES, Figure, Link, Row, Table
from libero_ivra.report.writer import write_comparison
from libero_ivra.spec import build_spec
from libero_ivra.store import STORE_NAME

HOSTILE = '<script>alert("x")</script>'
ESCAPED = "&lt;script&gt;alert(&#34;x&#34;)&lt;/script&gt;"


def test_paths_and_stored_errors_reach_the_pages_escaped(tmp_path):
    checkpoint = tmp_path / HOSTILE  # a folder whose name is markup (the quotes and slash make subfolders)
    checkpoint.mkdir(parents=True)
    store = open_store(tmp_path / "runs")
    common = dict(suite="goal", model="openvla", checkpoint=str(checkpoint), tasks=(0,), trials=4, max_steps=10)
    a = add_run(store, build_spec(**common), lambda k: k.trial < 2, error=lambda k: HOSTILE if k.trial == 3 else None)
    b = add_run(store, build_spec(**common, ivra=True), lambda k: k.trial < 3)
    comparison = write_comparison(tmp_path / "report", tmp_path / "runs" / STORE_NAME, compare(store, [(a, b)]))
    store.close()
    config = tmp_path / "nightly.toml"
    config.write_text(f'suites = ["goal"]\nmodels = ["{STAND_IN}"]\ntasks = [0]\ntrials = 2\nmax_steps = 5\n')
    cfg = load_config(config, store=tmp_path / HOSTILE / "nightly")
    nightly = write_night(cfg.report, night(cfg, fake_executor(lambda k: True)))

    stylesheet = resources.files("libero_ivra.report").joinpath("report.css").read_text()
    pages = [comparison, nightly, nightly.parent / "history.html"]
    for page in pages:
        html = page.read_text()
        assert stylesheet.strip() in html  # rendered from the package's templates
        assert "<script" not in html and f"{tmp_path}/{ESCAPED}" in html  # the checkpoint, or the nightly store
    assert "(1 with errors)" in comparison.read_text()


def test_every_value_given_to_the_building_blocks_is_escaped():
    parts = TEMPLATES.get_template("parts.html").module
    html = "".join(str(block) for block in (
        parts.table(Table([HOSTILE], [Row([HOSTILE], css=HOSTILE, links=[Link(HOSTILE, HOSTILE)])])),
        parts.figure(Figure(HOSTILE, HOSTILE, HOSTILE)), parts.warnings([HOSTILE])))
    assert "<script" not in html and html.count(ESCAPED) == 9  # header, cell, class, link, href, src, alt, caption, warning
