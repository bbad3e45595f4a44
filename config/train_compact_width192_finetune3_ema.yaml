# config/train_compact_width192_finetune3.yaml (the fine-tuning cycle of the packaged weights)
# with the moving average of the weights of issue 9 (train.ema_decay 0.998: about the last 500
# steps). The weights (last.pt) train exactly as with that config; the average is validated
# beside them at every epoch (ema_* columns of val_log.csv) and written as last_ema.pt.
# Measured (session 18, on the session-17 weights, 80 minutes, 7,489 steps): on the 448 held-out
# TO pairs with noise the weights 3.86 / 1.46 deg and the average 3.87 / 1.49 deg mean / median;
# the weights became the packaged default (model card, "Session 18 weights").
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
  ema_decay: 0.998
