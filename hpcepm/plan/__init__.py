"""Planning a campaign before it runs: what it will cost (cost model, memory, SLURM shape) and where its
samples should go (adaptive R windows around the susceptibility peak). docs/PLANNING.md is the reference.

    costmodel   the functional form of a sample's cost, its fit, its prediction with an uncertainty
    machinefit  the machine terms of that form: fitted to engine runs, rescaled by other timings
    units       unit times of the engine's operations per lattice, memory-bandwidth slow-down
    calibrate   calibration data: the packaged or saved calibration, the task times of result files
    measure     a calibration measured on this machine: engine runs, unit times, slow-down, precision ratios,
                lazy / eager path ratios
    memory      bytes per worker (array inventory), result-file and checkpoint sizes
    planner     the per-(D, L) table, totals and the SLURM shape of a job
    refine      a job extended around the chi_dis peak of a coarse scan

The flags, printing and exit codes of --plan / --refine are hpcepm.cli.plan's.
"""
