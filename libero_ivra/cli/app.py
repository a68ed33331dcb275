"""The typer app ``libero-ivra``: every command registered once, in the order ``--help`` lists them."""

import typer

from libero_ivra.cli import campaigns, looking, runs, serving, tools

app = typer.Typer(add_completion=False, no_args_is_help=True, help="LIBERO benchmark runner for IVRA on VLA policies.")

app.command()(runs.run)
app.command()(looking.suites)
app.add_typer(looking.preset_app, name="preset")
app.command()(looking.results)
app.command("make-tiny")(tools.make_tiny)
app.command()(runs.compare)
app.command()(runs.sweep)
app.command()(tools.plan)
app.command()(looking.report)
app.command()(campaigns.nightly)
app.add_typer(campaigns.baseline_app, name="baseline")
app.command()(looking.show)
app.command()(looking.affinity)
app.command()(serving.serve)
app.command()(serving.crosscheck)
