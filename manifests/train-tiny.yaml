# Random weights built from configs: runs in seconds on a CPU (the tests' preset).
preset: tiny
batch_size: 2
max_steps: 4
save_every: 2
