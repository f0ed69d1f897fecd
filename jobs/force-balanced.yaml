# The paper's force-balanced start (force_balanced, revision 2) against the standard one
# (jobs/force-balanced-standard.yaml: the same sizes, R values and sample counts): the paper checks that
# force balance does not move the transition, and that the results "quickly converge ... with increasing L".
# 4 L x 11 R x (200 + 100 + 50 + 40) samples = 4290 tasks
# Figure: python scripts/variant_figures.py results/force-balanced-standard.h5 results/force-balanced.h5
#             --out docs/figures/force-balanced.png
name: force-balanced
variant: force_balanced
seed: 11
gamma_max: 2.0
dgamma: 0.01
threads: 1
output: ../results/force-balanced.h5
ensembles:
  - dim: 2
    L: [16, 32, 64, 128]
    R: {start: 0.1, stop: 0.6, step: 0.05}
    samples: {16: 200, 32: 100, 64: 50, 128: 40}
