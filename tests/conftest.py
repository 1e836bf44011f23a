import torch

# Two cores on CI: more threads than cores makes small batched ops many times slower.
torch.set_num_threads(min(2, torch.get_num_threads()))
