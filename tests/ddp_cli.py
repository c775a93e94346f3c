"""``vcrl`` with one observer, for tests/test_ddp.py: wherever a stage saves a checkpoint, every rank
also writes a digest of its own module's weights (sha256 of each tensor's bytes) and its last
logged metrics to $VCRL_RANK_DUMPS/DIR-NAME.rankR.json, so the test can compare what the ranks
hold. Lightning's ddp runs this file again for the other ranks, so they are observed too. Run it
like ``vcrl``: ``python tests/ddp_cli.py encode ...``.
"""

import hashlib
import json
import os
from pathlib import Path

import vcrl.encode
import vcrl.hyperfit
from vcrl import cli


def _digest(tensor) -> str:
    return hashlib.sha256(tensor.detach().cpu().contiguous().numpy().tobytes()).hexdigest()


def _observed(save):
    def save_and_dump(trainer, path):
        saved = save(trainer, path)
        dumps = Path(os.environ["VCRL_RANK_DUMPS"])
        dumps.mkdir(parents=True, exist_ok=True)
        record = {
            "world_size": trainer.world_size,
            "digest": {name: _digest(t) for name, t in trainer.lightning_module.state_dict().items()},
            "metrics": {name: float(value) for name, value in trainer.callback_metrics.items()},
        }
        (dumps / f"{Path(path).parent.name}-{Path(path).stem}.rank{trainer.global_rank}.json").write_text(
            json.dumps(record)
        )
        return saved

    return save_and_dump


if __name__ == "__main__":
    vcrl.encode.save_weights = _observed(vcrl.encode.save_weights)
    vcrl.hyperfit.save_weights = _observed(vcrl.hyperfit.save_weights)
    cli.run()
