# Fit a PCA-Gaussian generator to generated 'shrub' trees: treegen fit --config configs/shrub.yaml
data:
  species: shrub
  n: 16            # trees in the collection
  seed: 0
  max_branches: 24
grid: [32, 32]     # H rings x W points per branch
weights: {lambda_m: 1.0, lambda_p: 1.0, lambda_s: 1.0}
registration: {rotation: upright, strategy: auto, reparam: false}   # see docs/template.md
karcher: {iterations: 4, tol: 0.001, min_support: 0.1}   # min_support: share of the trees a template slot must be in
model: {n_components: 0.99, truncation: 3.0, min_branch_fraction: 0.05, presence: sampled}
samples: 8
seed: 0
output: runs/shrub
backend: {name: inprocess, workers: null}
