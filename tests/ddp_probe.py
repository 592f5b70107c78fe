"""Run train.main() under torchrun, then save this rank's final weights (used by test_distributed.py)."""
import os
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import train  # noqa: E402

config = {k: getattr(train, k) for k in train.CONFIG_KEYS}
train.configure(config, sys.argv[1:], extra_keys=train.MODEL_KEYS)
vars(train).update(config)
model, _ = train.main()
torch.save(model.state_dict(), os.path.join(train.out_dir, f"rank{os.environ['RANK']}.pt"))
