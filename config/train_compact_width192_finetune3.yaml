# A third training cycle of the packaged 192-channel default, longer and at a higher rate than
# the second (config/train_compact_width192_finetune_wsd.yaml: 2e-4, 55 minutes, no gain on the
# held-out pairs): --init-from the packaged weights, a 100-step warm-up to 5e-4 (a little above
# the first cycle's 4e-4, which gave the packaged weights their last gain), held flat
# (restart_first = epochs: the cosine hardly moves), then a linear decay to zero over the last
# half of --time-budget-min (train.final_decay_fraction). The flat half is meant to learn
# more, not only to re-anneal. Sizes and losses are those of train_compact_width192.yaml.
# Measured (session 14; three invocations of 15, 29 and 92 minutes, the decay over the last
# 46; 5,078 steps, 1 thread beside benchmarks): last.pt 4.54 deg on the validation pairs (the
# packaged weights: 4.71 in the same run) and, on the 448 held-out pairs TO with noise,
# 4.16 / 1.67 deg mean / median, Error(t) 0.042, against 4.27 / 1.70 / 0.043; shipped as the
# default checkpoint at the end of session 14 (model card, "Session 14 weights"). Session 15
# ran it again on those weights (130 minutes, 4,843 steps): 4.05 / 1.59 deg held out, the
# default checkpoint in sessions 15 and 16 (model card, "Session 15 weights"). Session 17 ran
# a fifth cycle (45 minutes at one thread, then resumed for 58 at two; 7,784 steps): 3.96 /
# 1.50 deg held out, the default checkpoint in session 17 (model card, "Session 17 weights").
# Session 18 ran a sixth (train_compact_width192_finetune3_ema.yaml: this config plus a moving
# average of the weights; 80 minutes alone at two threads, 7,489 steps): 3.87 / 1.45 deg held
# out, the default checkpoint in session 18 (model card, "Session 18 weights"). Session 19 ran a
# seventh with this config (85 minutes alone at two threads, 7,483 steps): 3.88 / 1.43 deg held
# out (model card, "Session 19 weights"). Session 20 ran an eighth with --seed 8 (new crops,
# rotations and noise; 65 minutes alone, 7,473 steps): 3.74 / 1.39 deg held out, the default
# checkpoint since (model card, "Session 20 weights"). Session 21 ran a ninth with --seed 9 (95
# minutes alone on a slow day, 5,236 steps): 3.85 / 1.39 deg held out, not shipped. Session 22
# ran a tenth with --seed 10 (110 minutes alone, 7,372 steps): 3.82 / 1.41 deg held out, and
# the average of the packaged weights and the last two cycles (train.average_weights) 3.77 /
# 1.32 deg; neither shipped (model card, "A tenth cycle and a three-way average").
model:
  tfmr:
    num_neighbors: 16
    local_channels: [32, 64, 96]
    attention_channels: 192
loss:
  weight_similarity: 1.0
train:
  lr: 0.0005
  warmup_steps: 100
  bf16: true
  restart_first: 600
  restart_mult: 1
  final_decay_fraction: 0.5
