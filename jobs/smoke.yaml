# Smoke job: a tiny 2D campaign that runs in a few seconds (used by the tests of every part).
# 2 L x 3 R x 2 samples = 12 tasks, a few ms of CPU each (about 0.05 s for the job).
name: smoke
variant: standard
seed: 20220421
gamma_max: 0.6          # past the yield strain of these small lattices
dgamma: 0.02            # 31 grid strains
threads: 1
output: smoke.h5        # relative to this file's directory
ensembles:
  - dim: 2
    L: [8, 12]
    R: [0.3, 0.6, 0.9]
    samples: 2
