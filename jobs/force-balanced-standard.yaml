# The standard start at the sizes, R values and sample counts of jobs/force-balanced.yaml (its counterpart).
# 4 L x 11 R x (200 + 100 + 50 + 40) samples = 4290 tasks
name: force-balanced-standard
variant: standard
seed: 11
gamma_max: 2.0
dgamma: 0.01
threads: 1
output: ../results/force-balanced-standard.h5
ensembles:
  - dim: 2
    L: [16, 32, 64, 128]
    R: {start: 0.1, stop: 0.6, step: 0.05}
    samples: {16: 200, 32: 100, 64: 50, 128: 40}
