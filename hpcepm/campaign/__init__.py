"""Running a campaign: the tasks of a job, over MPI or in one process, into one result file.

    setup      the RunSetup: job, tasks (shard), output checks, writing mode (rank 0, then broadcast)
    scheduler  master / worker / one process: who runs which task, in which order, and stopping
    runner     one task: resume or start, advance, periodic checkpoints, its row in the file
    signals    the stop signals (SIGTERM, SIGUSR1, SIGINT) and how long their handlers stay
    progress   done/total per (D, L), rate and ETA

The command line (arguments, the run's sequence, exit codes) is hpcepm.cli.campaign.
"""
