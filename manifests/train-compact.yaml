# The CPU preset: frozen EfficientNet-Lite0 features cached once per frame beside the run, a 256-wide 4-layer
# Llama from scratch with a 4k BPE trained on the shards' text. Sized for the README experiment on a 2-core machine
# shared with other work: 240 of the build's train episodes, at most 30 minutes of training (time_budget_min stops
# it with a checkpoint), one intra-op thread (faster than two on an oversubscribed CPU).
preset: compact
batch_size: 8
lr: 5.0e-4
warmup_steps: 100
max_steps: 1200
time_budget_min: 30
train_episodes: 240
torch_threads: 1
save_every: 200
log_every: 25
num_workers: 2
seed: 0
model:
  hidden_size: 256
  num_layers: 4
  num_heads: 4
  intermediate_size: 768
  vocab_size: 4096
  image_size: 128
history: {f_max: 2.0, stability: 6.0, max_frames: 8, grid: 2, pool_decay: 6.0}
