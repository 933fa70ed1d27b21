"""The tiny VLA's tokenizer: a word-level `tokenizers` model trained on the corpus, plus action bins.

Layout of the vocabulary (``V`` = total size):

    0..3                 <pad> <s> </s> <unk>
    4..V-257             corpus words, most frequent first
    V-256..V-1           the 256 action-bin tokens

Action bins follow OpenVLA's convention exactly (so the same decoding code serves both models):
a normalised value ``x`` in ``[-1, 1]`` gets the digit ``d = np.digitize(x, linspace(-1, 1, 256))``
(1..256) and the token ``V - d``. Bin ``b = d - 1`` (0..255) is therefore token ``V - 1 - b``: the
LAST id is the most negative bin. Decoding maps bin ``min(b, 254)`` to the centre of the
``b``-th of the 255 intervals between the 256 edges (bin 255 only holds x == +1 exactly).
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vla_steer.errors import ModelError

PAD, BOS, EOS, UNK = "<pad>", "<s>", "</s>", "<unk>"
SPECIAL_TOKENS = (PAD, BOS, EOS, UNK)
N_ACTION_BINS = 256
ACTION_BINS_FILE = "action_bins.json"


def action_token_name(bin_index: int) -> str:
    return f"<act_{bin_index:03d}>"


# ---- action bins ------------------------------------------------------------------------------
@dataclass(frozen=True)
class ActionBins:
    """The mapping between normalised action values, bins and token ids (OpenVLA's convention)."""

    vocab_size: int
    n_bins: int = N_ACTION_BINS
    low: float = -1.0
    high: float = 1.0
    convention: str = "openvla"  # token id = vocab_size - 1 - bin

    @property
    def edges(self) -> np.ndarray:
        return np.linspace(self.low, self.high, self.n_bins)

    @property
    def centers(self) -> np.ndarray:
        edges = self.edges
        return (edges[:-1] + edges[1:]) / 2.0

    @property
    def first_id(self) -> int:
        return self.vocab_size - self.n_bins

    @property
    def token_ids(self) -> range:
        return range(self.first_id, self.vocab_size)

    def is_action_id(self, token_id: int) -> bool:
        return self.first_id <= int(token_id) < self.vocab_size

    def value_to_bin(self, values: np.ndarray) -> np.ndarray:
        clipped = np.clip(np.asarray(values, dtype=np.float64), self.low, self.high)
        return np.digitize(clipped, self.edges) - 1

    def bin_to_id(self, bins: np.ndarray) -> np.ndarray:
        return self.vocab_size - 1 - np.asarray(bins, dtype=np.int64)

    def id_to_bin(self, token_ids: np.ndarray) -> np.ndarray:
        return self.vocab_size - 1 - np.asarray(token_ids, dtype=np.int64)

    def encode(self, values: np.ndarray) -> np.ndarray:
        """Normalised values in [low, high] -> token ids (int64, same shape)."""
        return self.bin_to_id(self.value_to_bin(values))

    def decode(self, token_ids: np.ndarray) -> np.ndarray:
        """Token ids -> normalised values (bin centres)."""
        ids = np.asarray(token_ids, dtype=np.int64)
        if ids.size and (ids.min() < self.first_id or ids.max() >= self.vocab_size):
            raise ModelError(f"token ids outside the action bins {self.first_id}..{self.vocab_size - 1}")
        return self.centers[np.clip(self.id_to_bin(ids), 0, self.n_bins - 2)]

    def to_json(self) -> dict[str, Any]:
        spec = asdict(self)
        spec["token_id_range"] = [self.first_id, self.vocab_size - 1]
        spec["mapping"] = (
            "bin b = digitize(x, linspace(low, high, n_bins)) - 1 in 0..n_bins-1; "
            "token id = vocab_size - 1 - b; decode: centre of interval min(b, n_bins-2)"
        )
        return spec

    @classmethod
    def from_json(cls, spec: dict[str, Any], source: str = ACTION_BINS_FILE) -> ActionBins:
        try:
            bins = cls(
                int(spec["vocab_size"]),
                int(spec["n_bins"]),
                float(spec["low"]),
                float(spec["high"]),
                str(spec.get("convention", "openvla")),
            )
        except (KeyError, TypeError, ValueError) as err:
            raise ModelError(
                f"{source}: malformed action bin spec ({err!r}); expected vocab_size, n_bins, low, high"
            ) from err
        if bins.convention != "openvla":
            raise ModelError(f"{source}: unknown action bin convention {bins.convention!r}; expected 'openvla'")
        return bins

    def save(self, path: Path) -> None:
        path.write_text(json.dumps(self.to_json(), indent=2))


def action_to_token_ids(normalized: np.ndarray, vocab_size: int) -> np.ndarray:
    """Normalised actions (..., 7) in [-1, 1] -> action token ids (same shape)."""
    return ActionBins(vocab_size).encode(normalized)


def token_ids_to_action(token_ids: np.ndarray, vocab_size: int) -> np.ndarray:
    """Action token ids -> normalised actions (bin centres)."""
    return ActionBins(vocab_size).decode(token_ids)


# ---- tokenizer ----------------------------------------------------------------------------------
def train_tokenizer(corpus: Iterable[str], min_frequency: int = 1) -> Any:
    """A word-level tokenizer trained on ``corpus`` with the action bins as the last 256 ids.

    Returns a ``transformers.PreTrainedTokenizerFast``; text is lower-cased and split on
    whitespace and punctuation; unseen words map to ``<unk>``.
    """
    from tokenizers import Tokenizer, normalizers, pre_tokenizers, processors
    from tokenizers.models import WordLevel
    from tokenizers.trainers import WordLevelTrainer

    tok = Tokenizer(WordLevel(unk_token=UNK))
    tok.normalizer = normalizers.Sequence([normalizers.NFKC(), normalizers.Lowercase(), normalizers.Strip()])
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    trainer = WordLevelTrainer(special_tokens=list(SPECIAL_TOKENS), min_frequency=min_frequency)
    tok.train_from_iterator(list(corpus), trainer=trainer)
    base = tok.get_vocab_size()
    # Added in descending bin order so that bin b lands on id V - 1 - b (OpenVLA's convention).
    tok.add_tokens([action_token_name(b) for b in reversed(range(N_ACTION_BINS))])
    bos_id = tok.token_to_id(BOS)
    tok.post_processor = processors.TemplateProcessing(single=f"{BOS} $A", special_tokens=[(BOS, bos_id)])
    wrapped = wrap_tokenizer(tok)
    _check_layout(wrapped, base)
    return wrapped


def wrap_tokenizer(tok: Any) -> Any:
    from transformers import PreTrainedTokenizerFast

    # clean_up_tokenization_spaces: 5.x defaults to False, 4.40 to True (it would glue " ," to ",")
    return PreTrainedTokenizerFast(
        tokenizer_object=tok,
        bos_token=BOS,
        eos_token=EOS,
        unk_token=UNK,
        pad_token=PAD,
        model_max_length=512,
        clean_up_tokenization_spaces=False,
    )


def _check_layout(tokenizer: Any, base_size: int) -> None:
    size = len(tokenizer)
    if size != base_size + N_ACTION_BINS:
        raise ModelError(f"tokenizer has {size} ids; expected {base_size} words + {N_ACTION_BINS} action bins")
    if tokenizer.convert_tokens_to_ids(action_token_name(0)) != size - 1:
        raise ModelError("action bin 0 is not the last vocabulary id")


def load_tokenizer(directory: Path) -> Any:
    """Load a saved tokenizer; ModelError naming the file when it is missing or unreadable."""
    from transformers import PreTrainedTokenizerFast

    path = Path(directory) / "tokenizer.json"
    if not path.is_file():
        raise ModelError(f"{path} is missing: the model directory needs its tokenizer")
    try:
        tokenizer = PreTrainedTokenizerFast.from_pretrained(str(directory), local_files_only=True)
    except (OSError, ValueError) as err:
        raise ModelError(f"{path}: cannot load the tokenizer: {err}") from err
    if tokenizer.convert_tokens_to_ids(action_token_name(0)) != len(tokenizer) - 1:
        raise ModelError(f"{path}: action bin 0 is not the last id of the vocabulary")
    return tokenizer


class InstructionEncoder:
    """Instruction text -> ``[<s>, word ids...]``, warning once about words the tokenizer lacks.

    Unknown words map to ``<unk>``; each unknown word is reported once per encoder (one warning
    per instruction that brings new unknown words, listing all of them), never raised.
    """

    def __init__(self, tokenizer: Any):
        self.tokenizer = tokenizer
        self.unk_id = tokenizer.convert_tokens_to_ids(UNK)
        self._reported: set[str] = set()
        self._cache: dict[str, list[int]] = {}

    def __call__(self, text: str) -> list[int]:
        if text not in self._cache:
            self._cache[text] = self._encode(text)
        return self._cache[text]

    def _encode(self, text: str) -> list[int]:
        encoding = self.tokenizer._tokenizer.encode(text)
        unknown = [
            tok
            for tok, tid in zip(_surface_words(self.tokenizer, text, encoding), encoding.ids)
            if tid == self.unk_id and tok not in self._reported
        ]
        if unknown:
            self._reported.update(unknown)
            warnings.warn(
                f"instruction {text!r}: unknown words {sorted(set(unknown))} map to {UNK}", UserWarning, stacklevel=3
            )
        return list(encoding.ids)


def _surface_words(tokenizer: Any, text: str, encoding: Any) -> list[str]:
    """The original text of each token of an encoding (special tokens get their own name)."""
    out = []
    for tid, offset in zip(encoding.ids, encoding.offsets):
        start, end = offset
        out.append(text[start:end] if end > start else tokenizer.convert_ids_to_tokens(tid))
    return out
