# The 2D campaign of Rossi, Biroli, Ozawa, Tarjus, Zamponi (arXiv:2204.10683), for a cluster.
# The paper used L = 256 ... 4096 with 1000-2000 / 400-600 / 400-600 / 200-400 / 100-200 samples:
# here the upper counts in a dense window around the crossover, the lower ones on its wings.
#   core:  11 R x (2000 + 600 + 600 + 400 + 200) = 41800 tasks
#   wings: 10 R x (1000 + 400 + 400 + 200 + 100) = 21000 tasks
#   total: 41800 + 21000 = 62800 tasks.
# Cost ~ N^2: one L=4096 sample is ~65000 times an L=256 one; size the allocation with
# slurm/README.md. Move the R window if R_c(L) turns out elsewhere: seeds are keyed by the R value,
# so adding R values or samples later extends the same result file.
name: paper-2d
variant: standard
seed: 2204106832
gamma_max: 2.0          # past the yield (gamma ~ 0.5-1.1) into the steady state; cannot be raised later
dgamma: 0.01            # 201 grid strains (Delta n_max, Delta sigma_max are exact, not on the grid)
threads: 4              # FFTW threads per worker (part of the model: fixed here, never guessed)
output: paper-2d.h5     # relative to this file's directory
ensembles:
  - dim: 2              # core: around the crossover
    L: [256, 512, 1024, 2048, 4096]
    R: {start: 0.40, stop: 0.60, step: 0.02}          # 11 values
    samples: {256: 2000, 512: 600, 1024: 600, 2048: 400, 4096: 200}
  - dim: 2              # wings, low side
    L: [256, 512, 1024, 2048, 4096]
    R: {start: 0.30, stop: 0.38, step: 0.02}          # 5 values
    samples: {256: 1000, 512: 400, 1024: 400, 2048: 200, 4096: 100}
  - dim: 2              # wings, high side
    L: [256, 512, 1024, 2048, 4096]
    R: {start: 0.62, stop: 0.70, step: 0.02}          # 5 values
    samples: {256: 1000, 512: 400, 1024: 400, 2048: 200, 4096: 100}
