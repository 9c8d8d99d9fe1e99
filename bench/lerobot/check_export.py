"""Load a pi0.5 folder that `fact train --init` exported (`<run>/policy/`) with LeRobot's own
code, as LeRobot loads any checkpoint, and sample one action chunk through its processors.

For folders post-trained from the tiny parity fixture (`crates/fact-policy/tests/fixtures/
lerobot_pi05_tiny`): the fixture's tiny Gemma and SigLIP sizes are substituted as
`make_fixture.py` does, and the folder's own `tokenizer.json` is handed to the tokenizer step
(offline, no hub). LeRobot loads the weights strictly, so every name and shape must be
LeRobot's; fact's force module (`fact_force.safetensors`) is not LeRobot's and is not read.

    .venv-lerobot/bin/python bench/lerobot/check_export.py runs/pi05-tiny-fact/policy

Prints one JSON line: the action chunk's shape, whether it is finite, what was loaded. With
`--fact target/release/fact`, for a folder without a force module (LeRobot has no force path),
the same observation and initial noise also go to `fact sample --noise`, and the line adds the
largest difference between the two implementations' unnormalised actions.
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


def main(folder: Path, fact: str | None) -> None:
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
    task = "insert the key"
    batch = {"task": [task]}
    frames = {}
    for key, f in inputs.items():
        shape = f["shape"]
        if f["type"] == "VISUAL":
            # 8-bit frames of another size than the model's (LeRobot's datasets give them /255).
            frames[key] = torch.randint(0, 256, (40, 70, 3), generator=g, dtype=torch.uint8)
            batch[key] = (frames[key].permute(2, 0, 1).float() / 255.0)[None]
        else:
            batch[key] = torch.randn((1, *shape), generator=g)
    noise = torch.randn((1, policy.config.chunk_size, policy.config.max_action_dim), generator=g)
    done = pre(batch)
    with torch.no_grad():
        chunk = policy.predict_action_chunk(done, noise=noise)
    actions = post(chunk)
    report = {
        "cameras": [k for k, f in inputs.items() if f["type"] == "VISUAL"],
        "actions_shape": list(actions.shape),
        "finite": bool(torch.isfinite(actions).all()),
        "params": sum(p.numel() for p in policy.parameters()),
    }
    if fact is not None:
        if (folder / "fact_force.safetensors").exists():
            raise SystemExit("--fact compares a folder without a force module (LeRobot has no force path)")
        import subprocess
        import tempfile

        with tempfile.TemporaryDirectory() as tmp:
            obs = {
                "images": [
                    {"height": 40, "width": 70, "rgb": frames[k].flatten().tolist()}
                    for k in report["cameras"]
                ],
                "state": batch["observation.state"][0].tolist(),
                "wrench": [0.0] * (27 * 6),
                "history": [[0.0] * (27 * 6)] * 30,
                "instruction": task,
            }
            (Path(tmp) / "obs.json").write_text(json.dumps(obs))
            (Path(tmp) / "noise.json").write_text(json.dumps(noise.flatten().tolist()))
            out = subprocess.run(
                [fact, "sample", "--checkpoint", str(folder), "--observation", f"{tmp}/obs.json",
                 "--noise", f"{tmp}/noise.json", "--json"],
                check=True, capture_output=True, text=True,
            ).stdout
        theirs = torch.tensor(json.loads(out)["data"]).reshape(actions.shape[1:])
        report["fact_max_abs_diff"] = float((theirs - actions[0]).abs().max())
        report["actions_max_abs"] = float(actions.abs().max())
    print(json.dumps(report))


if __name__ == "__main__":
    args = sys.argv[1:]
    fact_bin = None
    if "--fact" in args:
        i = args.index("--fact")
        fact_bin = args[i + 1]
        del args[i : i + 2]
    main(Path(args[0]), fact_bin)
