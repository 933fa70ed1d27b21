"""Small stores and SAEs for the SAE tests (everything built locally, CI-sized)."""

from __future__ import annotations

from contextlib import contextmanager

import numpy as np
import pytest
import torch

from interp.activations import ActivationWriter, StoreSpec

D_IN, D_SAE = 32, 128


@contextmanager
def one_thread():
    """2 shared cores: one torch thread is far faster here (no OpenMP spinning against neighbours)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


@pytest.fixture(autouse=True)
def _one_thread():
    with one_thread():
        yield


def sparse_codes(n: int, d: int = D_IN, seed: int = 0, offset: float = 2.0) -> np.ndarray:
    """Rows made of a few of 96 random directions (what an SAE should find), plus an offset."""
    rng = np.random.default_rng(seed)
    dictionary = np.random.default_rng(99).standard_normal((96, d))
    codes = (rng.random((n, 96)) < 0.04) * rng.exponential(1.0, (n, 96))
    return (codes @ dictionary + offset).astype(np.float32)


def write_store(path, x: np.ndarray, dtype: str = "float32", model: str = "tiny", chunk_rows: int = 256):
    spec = StoreSpec(x.shape[1], dtype, model, 1, "model.layers.1.output", "instruction")
    with ActivationWriter(path, spec, chunk_rows=chunk_rows, overwrite=True) as w:
        for start in range(0, len(x), 16):
            w.append(x[start : start + 16], episode=start // 16, step=0, position=np.arange(len(x[start : start + 16])))
    return path


@pytest.fixture(scope="session")
def make_codes():
    """The :func:`sparse_codes` factory (helpers are shared as fixtures, not imports)."""
    return sparse_codes


@pytest.fixture(scope="session")
def make_store():
    """The :func:`write_store` factory."""
    return write_store


@pytest.fixture(scope="session")
def base_store(tmp_path_factory):
    """The 'base LM' residuals stage 1 trains on."""
    return write_store(tmp_path_factory.mktemp("base") / "base.h5", sparse_codes(4096, seed=0), model="base-lm")


@pytest.fixture(scope="session")
def vla_data() -> np.ndarray:
    """The 'VLA' residuals: same dictionary, shifted statistics (what stage 2 adapts to)."""
    return sparse_codes(2048, seed=1, offset=3.0) * 1.5


@pytest.fixture(scope="session")
def vla_store(tmp_path_factory, vla_data):
    return write_store(tmp_path_factory.mktemp("vla") / "vla.h5", vla_data, model="tiny-vla")


@pytest.fixture(scope="session")
def base_sae_dir(tmp_path_factory, base_store):
    """A stage-1 SAE trained by sae-lens's SAETrainer through :func:`sae.train.pretrain`."""
    from sae.train import PretrainConfig, pretrain

    config = PretrainConfig(d_sae=D_SAE, epochs=4, batch_size=128, l1_coefficient=1.0, lr=3e-3)
    with one_thread():  # session fixtures run before the per-test autouse one
        return pretrain(base_store, tmp_path_factory.mktemp("saes") / "base_l1", config)


@pytest.fixture(scope="session")
def other_bases(tmp_path_factory):
    """A JumpReLU SAE (sparsity term l0, recorded l0_coefficient 2.0) and a TopK SAE (no sparsity
    coefficient), initialised and saved by sae-lens itself."""
    from sae_lens import (
        JumpReLUTrainingSAE,
        JumpReLUTrainingSAEConfig,
        TopKTrainingSAE,
        TopKTrainingSAEConfig,
    )

    root = tmp_path_factory.mktemp("archs")
    torch.manual_seed(0)
    JumpReLUTrainingSAE(JumpReLUTrainingSAEConfig(d_in=32, d_sae=64, l0_coefficient=2.0)).save_inference_model(
        root / "jumprelu"
    )
    TopKTrainingSAE(TopKTrainingSAEConfig(d_in=32, d_sae=64, k=4)).save_inference_model(root / "topk")
    return root


# ---- small real models -------------------------------------------------------------------------
WORDS = "In What action should the robot take to open close the drawer pick up bowl ? Out : quickly slowly".split()


def word_tokenizer(size: int):
    """A WordLevel tokenizer of exactly ``size`` ids that prepends ``<s>`` (id 1) like Llama's."""
    from tokenizers import Tokenizer
    from tokenizers.models import WordLevel
    from tokenizers.pre_tokenizers import Whitespace
    from tokenizers.processors import TemplateProcessing
    from transformers import PreTrainedTokenizerFast

    vocab = {"<unk>": 0, "<s>": 1, "</s>": 2}
    for word in WORDS:
        vocab.setdefault(word, len(vocab))
    while len(vocab) < size:
        vocab[f"w{len(vocab)}"] = len(vocab)
    backend = Tokenizer(WordLevel(vocab, unk_token="<unk>"))
    backend.pre_tokenizer = Whitespace()
    backend.post_processor = TemplateProcessing(single="<s> $A", special_tokens=[("<s>", 1)])
    return PreTrainedTokenizerFast(tokenizer_object=backend, bos_token="<s>", eos_token="</s>", unk_token="<unk>")


def tiny_llama(vocab: int, layers: int = 3):
    from transformers import LlamaConfig, LlamaForCausalLM

    torch.manual_seed(0)
    return LlamaForCausalLM(
        LlamaConfig(
            vocab_size=vocab,
            hidden_size=32,
            intermediate_size=64,
            num_hidden_layers=layers,
            num_attention_heads=2,
            num_key_value_heads=1,
            bos_token_id=1,
            eos_token_id=2,
            pad_token_id=0,
        )
    ).eval()


class PatchBackbone(torch.nn.Module):
    """Stands in for OpenVLA's vision backbone: pixels -> [1, P, 24] patch features (8x8 patches)."""

    def __init__(self) -> None:
        super().__init__()
        self.conv = torch.nn.Conv2d(3, 24, kernel_size=8, stride=8)

    def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
        return self.conv(pixel_values).flatten(2).transpose(1, 2)


class OpenVLALike(torch.nn.Module):
    """A module in OpenVLA's attribute layout (vision_backbone, projector, language_model)."""

    def __init__(self) -> None:
        super().__init__()
        self.language_model = tiny_llama(32064)  # 32000 ids padded to a multiple of 64, as in OpenVLA
        with torch.no_grad():  # only action rows keep logits, so greedy decoding yields action bins
            keep = torch.zeros(32064, dtype=torch.bool)
            keep[31744:32000] = True
            self.language_model.lm_head.weight[~keep] = 0.0
        torch.manual_seed(1)
        self.vision_backbone, self.projector = PatchBackbone(), torch.nn.Linear(24, 32)


@pytest.fixture(scope="session")
def text_adapter():
    """A text-only 3-layer Llama (d_model 32) behind the HF causal-LM adapter."""
    from interp.adapters import HFCausalLMAdapter

    return HFCausalLMAdapter(tiny_llama(64), word_tokenizer(64))


@pytest.fixture(scope="session")
def vla_adapter():
    """An OpenVLA-layout VLA that reads the env's ``agentview_image``."""
    from interp.adapters import OpenVLAAdapter

    stats = {"q01": [-0.5] * 6 + [-1.0], "q99": [0.5] * 6 + [1.0], "mask": [True] * 6 + [False]}
    return OpenVLAAdapter(OpenVLALike().eval(), word_tokenizer(32000), stats, image_key="agentview_image")


def demo_file(path, instructions: list[str], steps: int = 3, size: int = 16, seed: int = 0):
    """A LIBERO-format file with one demo per instruction (random images, task = first word)."""
    from rollouts.datasets import LIBERO_OBS_KEYS, EpisodeRecord, write_demos

    rng = np.random.default_rng(seed)

    def record(i: int, instruction: str) -> EpisodeRecord:
        obs = {k: rng.standard_normal((steps, 3)) for k in LIBERO_OBS_KEYS}
        for camera in ("agentview_rgb", "eye_in_hand_rgb"):
            obs[camera] = rng.integers(0, 256, (steps, size, size, 3), dtype=np.uint8)
        return EpisodeRecord(
            task=instruction.split()[0],
            style="",
            instruction=instruction,
            seed=i,
            success=True,
            actions=np.zeros((steps, 7)),
            states=np.zeros((steps, 5)),
            robot_states=np.zeros((steps, 9)),
            rewards=np.zeros(steps),
            dones=np.zeros(steps),
            init_state=np.zeros(5),
            model_file="<mujoco/>",
            obs=obs,
        )

    write_demos(
        path,
        (record(i, s) for i, s in enumerate(instructions)),
        env_args={},
        problem_info={"language_instruction": instructions[0]},
    )
    return path


@pytest.fixture(scope="session")
def demos_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("demos")
    demo_file(root / "a.hdf5", ["open the drawer", "close the drawer"])
    demo_file(root / "b.hdf5", ["pick up the bowl"], seed=1)
    return root
