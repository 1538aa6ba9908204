"""The ``swarmlink`` command line."""

from __future__ import annotations

import typer

app = typer.Typer(help="Decentralized connectivity control of robot swarms over lossy radios.")


@app.callback()
def main() -> None:
    """swarmlink: simulate, run and analyse connectivity-controlled robot swarms."""


@app.command()
def version() -> None:
    """Print the swarmlink version."""
    from swarmlink import __version__

    typer.echo(__version__)
