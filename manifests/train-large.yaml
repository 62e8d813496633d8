# A local Qwen2-VL-kind weights directory (save_pretrained, with its tokenizer) on a GPU machine.
preset: large
batch_size: 4
lr: 2.0e-5
model: {lm_path: /models/Qwen2-VL-2B-Instruct}
