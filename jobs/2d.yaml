# A real small 2D campaign across the brittle-ductile crossover (R_c ~ 0.4-0.7 in 2D at these sizes).
# 4 L x 15 R x (80 + 48 + 32 + 16) samples = 15 x 176 = 2640 tasks.
# Estimate (hpcepm.engine, 1 thread, measured on two samples per (L, R) on a loaded 2-core machine):
# 1.4 / 4 / 21 / 190 ms of CPU per task at L = 16 / 32 / 64 / 128, about 60 s for the whole job, so
# `mpirun -n 2` (one worker) on 2 cores should finish in 1-3 minutes, writes included.
name: 2d
variant: standard
seed: 1
gamma_max: 2.0          # yield (largest jump of n) at gamma ~ 0.3-1.1; mean curves level off by ~2
dgamma: 0.01            # 201 grid strains
threads: 1
output: ../results/2d.h5   # relative to this file's directory: <repo>/results/2d.h5
ensembles:
  - dim: 2
    L: [16, 32, 64, 128]
    R: {start: 0.2, stop: 0.9, step: 0.05}   # 15 values
    samples: {16: 80, 32: 48, 64: 32, 128: 16}
