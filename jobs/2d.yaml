# A real small 2D campaign across the brittle-ductile crossover (the chi_dis peak of dn_max sits at
# R ~ 0.2-0.3 at these sizes and moves down with L).
# 4 L x 15 R x (80 + 48 + 48 + 32) samples = 15 x 208 = 3120 tasks.
# Estimate (hpcepm.engine, 1 thread, measured on two samples per (L, R) on a loaded 2-core machine):
# 1.4 / 4 / 21 / 190 ms of CPU per task at L = 16 / 32 / 64 / 128, about 2 min for the whole job.
# Measured: `mpirun -n 2 --bind-to none hpcepm-campaign jobs/2d.yaml` took 90 s on 2 cores.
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
    R: {start: 0.05, stop: 0.75, step: 0.05}   # 15 values
    samples: {16: 80, 32: 48, 64: 48, 128: 32}
