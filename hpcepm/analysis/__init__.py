"""Ensemble statistics, finite-size scaling, error against run time, figures and the report (issue 5).

Data flows one way: reader (result files, docs/FORMAT.md) -> stats (per point) -> peaks, overshoot (per L)
-> scaling (across L) -> cost (error against CPU time) -> pipeline (the chain) -> figures, report.
`cli.main` runs it all (`hpcepm-analyze`); in Python:

    from hpcepm.analysis.reader import read_results
    from hpcepm.analysis.pipeline import Options, analyze
    a = analyze(read_results(["results.h5"]), Options(bootstrap=1000, seed=0))
"""
