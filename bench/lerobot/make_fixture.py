"""Reference outputs of LeRobot's own pi0.5 and pi0 at a tiny size, for fact's parity tests.

Builds `lerobot.policies.pi05.PI05Policy` or `lerobot.policies.pi0.PI0Policy` (LeRobot 0.6.1, transformers 5.5.x, CPU, float32)
with the Gemma 2B / 300M and SigLIP So400m configs shrunk to a few dozen channels, overwrites
every parameter from a seeded generator (LeRobot's default init leaves the adaptive norms'
dense layers at zero, which would leave time conditioning untested), runs it on fixed inputs,
noise and flow time, and writes

- OUT/model.safetensors and OUT/config.json: the checkpoint, as `PI05Policy.save_pretrained`
  writes it (LeRobot's parameter names);
- OUT/reference.safetensors: the inputs and the reference's intermediate and final outputs
  (image tokens, prefix embeddings, layer 0's keys and values after the prefix pass, the
  velocity at the first Euler step, the sampled actions, the per-element training loss);
- OUT/reference.json: the sizes, the seeds and the versions that made them;
- for pi0.5, LeRobot's pre- and post-processor as it saves them (with made-up statistics and
  a small tokenizer, OUT/tokenizer.json, in place of the hub's PaliGemma one) and
  OUT/processor_reference.safetensors: what they make of two states and an action chunk.

Run (offline, a few seconds on a CPU):

    python -m venv .venv-lerobot && .venv-lerobot/bin/pip install -r bench/lerobot/requirements.txt
    .venv-lerobot/bin/python bench/lerobot/make_fixture.py pi05 crates/fact-policy/tests/fixtures/lerobot_pi05_tiny
    .venv-lerobot/bin/python bench/lerobot/make_fixture.py pi0 crates/fact-policy/tests/fixtures/lerobot_pi0_tiny

The Rust tests read the folder and need neither Python nor a network.
"""

import json
import os
import sys
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch  # noqa: E402
import transformers  # noqa: E402
from safetensors.torch import save_file  # noqa: E402

import lerobot  # noqa: E402
from lerobot.configs import FeatureType, PolicyFeature  # noqa: E402
from lerobot.policies.pi0 import modeling_pi0  # noqa: E402
from lerobot.policies.pi0.configuration_pi0 import PI0Config  # noqa: E402
from lerobot.policies.pi05 import modeling_pi05  # noqa: E402
from lerobot.policies.pi05.configuration_pi05 import PI05Config  # noqa: E402

VARIANTS = {
    "pi05": (modeling_pi05, PI05Config, modeling_pi05.PI05Policy),
    "pi0": (modeling_pi0, PI0Config, modeling_pi0.PI0Policy),
}

SEED = 20261225
# The two Gemma towers: same depth, heads and head dim (their attention is joint); 8 heads,
# because LeRobot's joint forward reshapes with a literal 8 * head_dim.
PALIGEMMA = dict(width=64, depth=2, mlp_dim=128, num_heads=8, num_kv_heads=1, head_dim=16)
EXPERT = dict(width=48, depth=2, mlp_dim=96, num_heads=8, num_kv_heads=1, head_dim=16)
# SigLIP: 72-wide heads as So400m/14 has (a loader reads the head count from the width).
VISION = dict(hidden_size=144, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2, patch_size=14)
IMAGE = 56  # 4 x 4 patches of 14 px
VOCAB = 300
CHUNK = 10
STEPS = 10
BATCH = 2
CAMERAS = ["observation.images.base_0_rgb", "observation.images.left_wrist_0_rgb"]
ACTION_DIM = 7
PROMPT = 48  # token positions (some padded)


def shrink(modeling):
    """Substitute the tiny sizes in one modeling module (pi0 and pi0.5 each have their copy of
    `get_gemma_config` and their own references to the model classes)."""
    paligemma, expert = modeling.PaliGemmaForConditionalGenerationWithPiGemma, modeling.PiGemmaForCausalLM

    def tiny_gemma_config(variant):
        if variant == "gemma_2b":
            return modeling.GemmaConfig(**PALIGEMMA)
        if variant == "gemma_300m":
            return modeling.GemmaConfig(**EXPERT)
        raise ValueError(variant)

    def tiny_paligemma(config):
        """LeRobot sets the vision tower's So400m widths and the 257,152-token vocabulary
        after building the config; shrink them before the model is made."""
        vc = config.vision_config
        for k, v in VISION.items():
            setattr(vc, k, v)
        vc.projection_dim = PALIGEMMA["width"]
        config.text_config.vocab_size = VOCAB
        config._vocab_size = VOCAB  # noqa: SLF001
        config.image_token_index = VOCAB - 1
        return paligemma(config=config)

    def tiny_expert(config):
        """The expert's unused language-model head would be 257,152 rows too."""
        config.vocab_size = VOCAB
        return expert(config=config)

    modeling.get_gemma_config = tiny_gemma_config
    modeling.PaliGemmaForConditionalGenerationWithPiGemma = tiny_paligemma
    modeling.PiGemmaForCausalLM = tiny_expert


def tiny_tokenizer(out: Path):
    """A small Gemma-style tokenizer (SentencePiece-like BPE over "▁"-joined words, `<bos>`
    added in front, `<pad>` = 0), written as `tokenizer.json`, in place of the hub's
    PaliGemma one."""
    from tokenizers import Tokenizer, decoders, models, normalizers, pre_tokenizers, processors, trainers
    from transformers import PreTrainedTokenizerFast

    tok = Tokenizer(models.BPE(unk_token="<unk>", byte_fallback=False))
    tok.normalizer = normalizers.Replace(" ", "▁")
    tok.pre_tokenizer = pre_tokenizers.Metaspace(replacement="▁", prepend_scheme="first", split=False)
    tok.decoder = decoders.Metaspace(replacement="▁", prepend_scheme="first", split=False)
    corpus = [
        "Task: insert the key, State: 12 128 255 0 7 64;\nAction: ",
        "Task: push the button, State: 1 2 3 4 5 6 7 8 9 10;\nAction: ",
        "pick up the red block and place it in the bin",
        "wipe the board with the eraser until the mark is gone",
    ]
    trainer = trainers.BpeTrainer(
        vocab_size=VOCAB - 1, special_tokens=["<pad>", "<eos>", "<bos>", "<unk>"], show_progress=False
    )
    tok.train_from_iterator(corpus * 4, trainer)
    bos = tok.token_to_id("<bos>")
    tok.post_processor = processors.TemplateProcessing(single="<bos> $A", special_tokens=[("<bos>", bos)])
    tok.save(str(out / "tokenizer.json"))
    return PreTrainedTokenizerFast(
        tokenizer_object=tok, bos_token="<bos>", eos_token="<eos>", pad_token="<pad>", unk_token="<unk>"
    )


def processor_fixture(variant, config, out: Path):
    """LeRobot's pre- and post-processor with the tiny tokenizer and made-up dataset
    statistics, saved beside the checkpoint as LeRobot saves them, and what they make of two
    observations (pi0.5: the prompt with the state discretised into 256 bins; pi0: the task
    with its newline; the tokens and mask, the normalised state) and of an action chunk
    (unnormalised)."""
    from lerobot.policies.pi0 import processor_pi0
    from lerobot.policies.pi05 import processor_pi05

    processor, make = {
        "pi05": (processor_pi05, processor_pi05.make_pi05_pre_post_processors),
        "pi0": (processor_pi0, processor_pi0.make_pi0_pre_post_processors),
    }[variant]
    modeling = VARIANTS[variant][0]
    tokenizer = tiny_tokenizer(out)
    step = processor.TokenizerProcessorStep

    prompts = []

    def with_tokenizer(**kwargs):
        kwargs.pop("tokenizer_name", None)
        inst = step(tokenizer=tokenizer, **kwargs)
        tokenize = inst._tokenize_text

        def recorded(text):
            prompts.extend([text] if isinstance(text, str) else text)
            return tokenize(text)

        inst._tokenize_text = recorded
        return inst

    processor.TokenizerProcessorStep = with_tokenizer
    g = torch.Generator().manual_seed(SEED + 1)
    state_dim, action_dim = 8, ACTION_DIM
    q01 = torch.randn(state_dim, generator=g)
    stats = {
        "observation.state": {
            "q01": q01,
            "q99": q01 + 1 + torch.rand(state_dim, generator=g),
            "mean": torch.zeros(state_dim),
            "std": torch.ones(state_dim),
            "min": q01 - 1,
            "max": q01 + 3,
        },
        "action": {
            "q01": -torch.rand(action_dim, generator=g),
            "q99": torch.rand(action_dim, generator=g) + 0.5,
            "mean": torch.zeros(action_dim),
            "std": torch.ones(action_dim),
            "min": -torch.ones(action_dim) * 2,
            "max": torch.ones(action_dim) * 2,
        },
    }
    for cam in CAMERAS:
        stats[cam] = {
            k: torch.full((3, 1, 1), v) for k, v in {"mean": 0.5, "std": 0.25, "min": 0.0, "max": 1.0}.items()
        }
    pre, post = make(config, dataset_stats=stats)
    pre.save_pretrained(out)
    post.save_pretrained(out)
    # States around the quantile range, some outside it (clipped into the first and last bins).
    state = stats["observation.state"]["q01"] + torch.rand((BATCH, state_dim), generator=g) * 2.2 - 0.6
    batch = {
        "observation.state": state,
        "task": ["insert the key", "push_the button\nnow "],
        **{cam: torch.rand((BATCH, 3, IMAGE, IMAGE), generator=g) for cam in CAMERAS},
    }
    done = pre(batch)
    chunk = torch.rand((BATCH, CHUNK, action_dim), generator=g) * 2 - 1
    unnormalised = post(chunk)
    # A camera frame of another size and aspect, as the policy prepares it: resized without
    # distortion and padded to the model's resolution (openpi's resize_with_pad), then to [-1, 1].
    frame = torch.rand((1, 3, 40, 64), generator=g)
    prepared = modeling.resize_with_pad_torch(frame, IMAGE, IMAGE) * 2.0 - 1.0
    tensors = {
        "input.frame": frame,
        "output.frame": prepared,
        "input.state": state,
        "input.chunk": chunk,
        "output.tokens": done["observation.language.tokens"].to(torch.float32),
        "output.token_mask": done["observation.language.attention_mask"].to(torch.float32),
        "output.state": done["observation.state"],
        "output.chunk": unnormalised,
    }
    save_file({k: v.contiguous() for k, v in tensors.items()}, str(out / "processor_reference.safetensors"))
    return {"tasks": batch["task"], "prompts": prompts, "max_length": PROMPT}


def main(variant: str, out: Path):
    modeling, config_class, policy_class = VARIANTS[variant]
    shrink(modeling)
    torch.manual_seed(SEED)

    config = config_class(
        # The config keeps the real variants' names (LeRobot accepts no others); the widths
        # come from tiny_gemma_config, and a loader reads them from the tensors' shapes.
        paligemma_variant="gemma_2b",
        action_expert_variant="gemma_300m",
        dtype="float32",
        chunk_size=CHUNK,
        n_action_steps=CHUNK,
        num_inference_steps=STEPS,
        image_resolution=(IMAGE, IMAGE),
        tokenizer_max_length=PROMPT,
        device="cpu",
        input_features={
            **{c: PolicyFeature(type=FeatureType.VISUAL, shape=(3, IMAGE, IMAGE)) for c in CAMERAS},
            "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(8,)),
        },
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,))},
    )
    policy = policy_class(config)
    policy.eval()
    model = policy.model

    # Every parameter from one seeded generator, in the state dict's order.
    g = torch.Generator().manual_seed(SEED)
    with torch.no_grad():
        for name, p in sorted(model.named_parameters()):
            scale = 0.02 if "embed_tokens" in name else 1.0 / max(1, p.shape[-1]) ** 0.5
            if p.ndim == 1:
                scale = 0.1
            p.copy_(torch.randn(p.shape, generator=g) * scale)

    # Inputs: images in [-1, 1] at the model's resolution, the second camera absent in the
    # second sample; a prompt padded differently per sample.
    images = [torch.rand((BATCH, 3, IMAGE, IMAGE), generator=g) * 2 - 1 for _ in CAMERAS]
    img_masks = [torch.ones(BATCH, dtype=torch.bool), torch.tensor([True, False])]
    images[1][1] = -1.0  # LeRobot's padding for a missing camera
    tokens = torch.randint(0, VOCAB - 1, (BATCH, PROMPT), generator=g)
    lengths = [PROMPT, 19]
    masks = torch.zeros(BATCH, PROMPT, dtype=torch.bool)
    for b, n in enumerate(lengths):
        masks[b, :n] = True
        tokens[b, n:] = 0
    noise = torch.randn((BATCH, CHUNK, config.max_action_dim), generator=g)
    actions = torch.randn((BATCH, CHUNK, config.max_action_dim), generator=g)
    time = torch.tensor([0.3, 0.85])
    state = torch.randn((BATCH, config.max_state_dim), generator=g)
    # pi0 takes the state as a suffix token; pi0.5 reads it from the prompt.
    st = (state,) if variant == "pi0" else ()

    out.mkdir(parents=True, exist_ok=True)
    with torch.no_grad():
        image_tokens = [model.paligemma_with_expert.embed_image(im) for im in images]
        prefix_embs, prefix_pad, prefix_att = model.embed_prefix(images, img_masks, tokens, masks)
        # The prefix pass, as sample_actions runs it, for layer 0's cache.
        att_2d = modeling.make_att_2d_masks(prefix_pad, prefix_att)
        pos = torch.cumsum(prefix_pad, dim=1) - 1
        _, past = model.paligemma_with_expert.forward(
            attention_mask=modeling.prepare_attention_masks_4d(att_2d),
            position_ids=pos,
            past_key_values=None,
            inputs_embeds=[prefix_embs, None],
            use_cache=True,
        )
        k0, v0 = past.layers[0].keys, past.layers[0].values
        v_first = model.denoise_step(*st, prefix_pad, past, noise, torch.ones(BATCH))
        sampled = model.sample_actions(images, img_masks, tokens, masks, *st, noise=noise.clone())
        loss = model.forward(images, img_masks, tokens, masks, *st, actions, noise, time)

    tensors = {
        "input.noise": noise,
        "input.actions": actions,
        "input.time": time,
        "input.state": state,
        "input.tokens": tokens.to(torch.float32),
        "input.token_mask": masks.to(torch.float32),
        "output.prefix_embs": prefix_embs,
        "output.prefix_pad": prefix_pad.to(torch.float32),
        "output.layer0_k": k0,
        "output.layer0_v": v0,
        "output.velocity_t1": v_first,
        "output.actions": sampled,
        "output.loss": loss,
    }
    for i, (im, m, t) in enumerate(zip(images, img_masks, image_tokens, strict=True)):
        tensors[f"input.image{i}"] = im
        tensors[f"input.image{i}_mask"] = m.to(torch.float32)
        tensors[f"output.image{i}_tokens"] = t
    save_file({k: v.contiguous() for k, v in tensors.items()}, str(out / "reference.safetensors"))
    policy.save_pretrained(out)
    meta = {
        "what": f"LeRobot {policy_class.__name__} at a tiny size, random weights; see bench/lerobot/make_fixture.py",
        "variant": variant,
        "seed": SEED,
        "lerobot": lerobot.__version__,
        "transformers": transformers.__version__,
        "torch": torch.__version__,
        "paligemma": PALIGEMMA,
        "expert": EXPERT,
        "vision": VISION,
        "image": IMAGE,
        "vocab": VOCAB,
        "chunk": CHUNK,
        "steps": STEPS,
        "cameras": CAMERAS,
        "prompt_lengths": lengths,
        "time": time.tolist(),
    }
    meta["processor"] = processor_fixture(variant, config, out)
    (out / "reference.json").write_text(json.dumps(meta, indent=2) + "\n")
    print(f"wrote {out}: loss mean {loss.mean().item():.6f}, actions[0,0,:3] {sampled[0, 0, :3].tolist()}")


if __name__ == "__main__":
    if len(sys.argv) != 3 or sys.argv[1] not in VARIANTS:
        sys.exit("usage: make_fixture.py pi05|pi0 OUT_DIR")
    main(sys.argv[1], Path(sys.argv[2]))
