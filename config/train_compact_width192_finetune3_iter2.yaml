# An eleventh training cycle of the packaged 192-channel default: the cycle of
# train_compact_width192_finetune3.yaml (--init-from the packaged weights, a 100-step warm-up to
# 5e-4, flat, then a linear decay to zero over the last half of --time-budget-min), but trained
# with two TFMR iterations instead of the paper's one (L_fin is then the mean over both
# iterations' transforms). The second iteration starts from the first one's estimate, a few
# degrees off, which is the regime of the test-time iterations; a single-iteration run only sees
# the CG module's coarser start. A deviation from the paper ("we train ROPNet in a non-iterative
# manner"); test time keeps its two iterations. The iteration count is part of the model
# config, so the packaged weights load with --init-partial (every tensor is copied):
#   ropnet-train --data data/procedural --run-dir runs/s23/it2 --config THIS --init-from
#   ropnet_core/weights/ropnet_default.pt --init-partial --seed 11 --val-pairs 192 --no-progress
#   --checkpoint-every 200 --time-budget-min 85
# Measured (session 23; 85 minutes alone at two threads, 4,095 steps at a mean 1.21 s, against
# 0.86 s for session 22's single-iteration cycle): validation (192 pairs) 5.23, 5.37, 5.31,
# 5.83, 5.39, 5.16 deg after each epoch, against 4.4-5.4 for the ninth and tenth cycles from
# the same weights. On the 448 held-out pairs TO with noise (benchmarks/bench_iterations.py) last.pt
# gives 4.44 / 1.41 deg mean / median at the test-time two iterations, against the packaged
# 3.74 / 1.39: worse, so not shipped. It learned a two-step refiner: worse after one iteration
# (6.19 against 4.92 deg), better in the median from three on (1.09 against 1.25 deg; 0.91
# against 1.20 at six) and in Error(t) from three on, but never better in the mean.
model:
  tfmr:
    num_neighbors: 16
    local_channels: [32, 64, 96]
    attention_channels: 192
    iters_train: 2
loss:
  weight_similarity: 1.0
train:
  lr: 0.0005
  warmup_steps: 100
  bf16: true
  restart_first: 600
  restart_mult: 1
  final_decay_fraction: 0.5
