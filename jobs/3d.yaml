# A real small 3D campaign across the brittle-ductile crossover (R ~ 0.3-0.6 in 3D at these sizes).
# 4 L x 15 R x (80 + 48 + 32 + 16) samples = 15 x 176 = 2640 tasks.
# Estimate (hpcepm.engine, 1 thread, measured on two samples per (L, R) on a loaded 2-core machine):
# 4 / 14 / 44 / 130 ms of CPU per task at L = 8 / 12 / 16 / 20, about 70 s for the whole job, so
# `mpirun -n 2` (one worker) on 2 cores should finish in 1-3 minutes, writes included.
name: 3d
variant: standard
seed: 2
gamma_max: 2.0          # yield (largest jump of n) at gamma ~ 0.5-1.1; mean curves level off by ~2
dgamma: 0.01            # 201 grid strains
threads: 1
output: ../results/3d.h5   # relative to this file's directory: <repo>/results/3d.h5
ensembles:
  - dim: 3
    L: [8, 12, 16, 20]
    R: {start: 0.1, stop: 0.8, step: 0.05}   # 15 values
    samples: {8: 80, 12: 48, 16: 32, 20: 16}
