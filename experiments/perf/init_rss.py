"""Peak RSS of building and initializing a trainer (FAR keeps its LTM in the agent).

    .venv/bin/python experiments/perf/init_rss.py [--capacity 800] [--preset small]
"""

import argparse
import resource

import jax

from farc_jax import trainer
from farc_jax.config import replace
from farc_jax.presets import preset

p = argparse.ArgumentParser()
p.add_argument("--preset", default="small")
p.add_argument("--capacity", type=int, default=800)
args = p.parse_args()
cfg = preset(args.preset)
cfg = replace(cfg, method="far", far=replace(cfg.far, capacity=args.capacity))
tr = trainer.make_train(cfg)
jax.block_until_ready(tr.init())
tr.close()
print(f"{args.preset} far, LTM {args.capacity}: peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6:.1f} GB")
