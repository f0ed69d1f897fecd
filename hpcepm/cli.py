"""Console entry points; each subcommand lives in its own module and is imported lazily."""

from __future__ import annotations


def run_main(argv: list[str] | None = None) -> int:
    from .runcli import main

    return main(argv)


def campaign_main(argv: list[str] | None = None) -> int:
    from .campaign import main

    return main(argv)


def analyze_main(argv: list[str] | None = None) -> int:
    from .analysis.cli import main

    return main(argv)


def merge_main(argv: list[str] | None = None) -> int:
    from .merge import main

    return main(argv)
