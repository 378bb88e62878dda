# Fit a generator to your own trees: every tree file in data.folder (see README, "Fit your own trees").
#   for f in my_swc/*.swc; do treegen convert "$f" --grid 16 16 --out "my_trees/$(basename "$f" .swc).npz"; done
#   treegen fit --config configs/own_trees.yaml
data:
  folder: my_trees   # tree files (.npz) from treegen convert or treegen generate; all of them unless n is set
  n: null
grid: [16, 16]       # the grid the files were converted at (H rings x W points)
weights: {lambda_m: 1.0, lambda_p: 1.0, lambda_s: 1.0}
registration: {rotation: so3, strategy: auto, reparam: false}   # so3 for neurons and vessels; upright for plants
karcher: {iterations: 4, tol: 0.001, min_support: 0.1}
model: {n_components: 0.95, truncation: 3.0, min_branch_fraction: 0.05, presence: sampled}
samples: 4
seed: 0
output: runs/own
backend: {name: inprocess, workers: null}
