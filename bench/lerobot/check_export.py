"""Load a pi0.5 folder that `fact train --init` exported (`<run>/policy/`) with LeRobot's own
code, as LeRobot loads any checkpoint, and sample one action chunk through its processors.

For folders post-trained from the tiny parity fixture (`crates/fact-policy/tests/fixtures/
lerobot_pi05_tiny`): the fixture's tiny Gemma and SigLIP sizes are substituted as
`make_fixture.py` does, and the folder's own `tokenizer.json` is handed to the tokenizer step
(offline, no hub). LeRobot loads the weights strictly, so every name and shape must be
LeRobot's; fact's force module (`fact_force.safetensors`) is not LeRobot's and is not read.

    .venv-lerobot/bin/python bench/lerobot/check_export.py runs/pi05-tiny-fact/policy

Prints one JSON line: the action chunk's shape, whether it is finite, what was loaded.
"""

import json
import os
import sys
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
sys.path.insert(0, str(Path(__file__).parent))

import torch  # noqa: E402
from transformers import PreTrainedTokenizerFast  # noqa: E402

import make_fixture  # noqa: E402
from lerobot.policies.pi05 import modeling_pi05  # noqa: E402
from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action  # noqa: E402
from lerobot.processor.pipeline import PolicyProcessorPipeline  # noqa: E402


def main(folder: Path) -> None:
    make_fixture.shrink(modeling_pi05)
    policy = modeling_pi05.PI05Policy.from_pretrained(folder, strict=True)
    policy.eval()
    tokenizer = PreTrainedTokenizerFast(
        tokenizer_file=str(folder / "tokenizer.json"),
        bos_token="<bos>", eos_token="<eos>", pad_token="<pad>", unk_token="<unk>",
    )
    pre = PolicyProcessorPipeline.from_pretrained(
        folder, config_filename="policy_preprocessor.json",
        overrides={"tokenizer_processor": {"tokenizer": tokenizer}},
    )
    post = PolicyProcessorPipeline.from_pretrained(
        folder, config_filename="policy_postprocessor.json",
        to_transition=policy_action_to_transition, to_output=transition_to_policy_action,
    )
    config = json.loads((folder / "config.json").read_text())
    inputs = config["input_features"]
    g = torch.Generator().manual_seed(0)
    batch = {"task": ["insert the key"]}
    for key, f in inputs.items():
        shape = f["shape"]
        batch[key] = torch.rand((1, *shape), generator=g) if f["type"] == "VISUAL" else torch.randn((1, *shape), generator=g)
    done = pre(batch)
    with torch.no_grad():
        chunk = policy.predict_action_chunk(done)
    actions = post(chunk)
    print(json.dumps({
        "cameras": [k for k, f in inputs.items() if f["type"] == "VISUAL"],
        "actions_shape": list(actions.shape),
        "finite": bool(torch.isfinite(actions).all()),
        "params": sum(p.numel() for p in policy.parameters()),
    }))


if __name__ == "__main__":
    main(Path(sys.argv[1]))
