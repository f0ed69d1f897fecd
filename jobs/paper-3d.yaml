# The 3D campaign of Rossi, Biroli, Ozawa, Tarjus, Zamponi (arXiv:2204.10683), for a cluster.
# The paper used L = 48, 64, 80, 104, 128, 164 with 800-2000 / 800-1000 / 800-1000 / 400-1000 /
# 200-500 / 100-200 samples: here the upper counts in a dense window around the crossover, the lower
# ones on its wings.
#   core:  11 R x (2000 + 1000 + 1000 + 1000 + 500 + 200) = 62700 tasks
#   wings: 10 R x (800 + 800 + 800 + 400 + 200 + 100)     = 31000 tasks
#   total: 62700 + 31000 = 93700 tasks.
# Cost ~ N^2: one L=164 sample is ~1500 times an L=48 one; size the allocation with
# slurm/README.md. Move the R window if R_c(L) turns out elsewhere: seeds are keyed by the R value,
# so adding R values or samples later extends the same result file.
name: paper-3d
variant: standard
seed: 2204106833
gamma_max: 2.0          # past the yield (gamma ~ 0.5-1.1) into the steady state; cannot be raised later
dgamma: 0.01            # 201 grid strains (Delta n_max, Delta sigma_max are exact, not on the grid)
threads: 4              # FFTW threads per worker (part of the model: fixed here, never guessed)
output: paper-3d.h5     # relative to this file's directory
ensembles:
  - dim: 3              # core: around the crossover
    L: [48, 64, 80, 104, 128, 164]
    R: {start: 0.30, stop: 0.50, step: 0.02}          # 11 values
    samples: {48: 2000, 64: 1000, 80: 1000, 104: 1000, 128: 500, 164: 200}
  - dim: 3              # wings, low side
    L: [48, 64, 80, 104, 128, 164]
    R: {start: 0.20, stop: 0.28, step: 0.02}          # 5 values
    samples: {48: 800, 64: 800, 80: 800, 104: 400, 128: 200, 164: 100}
  - dim: 3              # wings, high side
    L: [48, 64, 80, 104, 128, 164]
    R: {start: 0.52, stop: 0.60, step: 0.02}          # 5 values
    samples: {48: 800, 64: 800, 80: 800, 104: 400, 128: 200, 164: 100}
