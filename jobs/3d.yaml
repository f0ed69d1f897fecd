# A real small 3D campaign across the brittle-ductile crossover (the chi_dis peak of dn_max sits at
# R ~ 0.29 at these sizes).
# 4 L x 15 R x (80 + 48 + 32 + 16) samples = 15 x 176 = 2640 tasks.
# Estimate (hpcepm.engine, 1 thread, measured on two samples per (L, R) on a loaded 2-core machine):
# 4 / 14 / 44 / 130 ms of CPU per task at L = 8 / 12 / 16 / 20, about 70 s for the whole job, so
# Measured: `mpirun -n 2 --bind-to none hpcepm-campaign jobs/3d.yaml` took 33 s on 2 cores.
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
