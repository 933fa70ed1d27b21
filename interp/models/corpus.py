"""The text corpus the tiny VLA's base LM is pretrained on, generated deterministically from a seed.

Real VLAs start from an LLM whose token space already carries meaning: "fast" sits near "quickly"
and "rapidly" because they occur in the same contexts. The token-space analysis (FFN value vectors
projected onto the vocabulary, clusters of "fast" / "slow" / "up" words) depends on that, so the
corpus is built to give it: every word of a synonym set is substituted into the same templates,
and the sets appear in the instructions of every task, in descriptions of motions and scenes, and in
explicit statements of similarity and contrast.
"""

from __future__ import annotations

import random
from collections.abc import Callable, Sequence

from rollouts import tasks as T

#: Synonym sets by concept; every member is substituted into the same sentence templates.
SYNONYMS: dict[str, tuple[str, ...]] = {
    "fast": ("quickly", "fast", "rapidly", "swiftly", "hastily", "speedily", "briskly"),
    "slow": ("slowly", "gently", "carefully", "leisurely", "cautiously", "steadily"),
    "fast_adj": ("quick", "fast", "rapid", "swift", "hasty", "brisk"),
    "slow_adj": ("slow", "gentle", "careful", "leisurely", "cautious", "steady"),
    "up": ("up", "upward", "upwards", "higher", "high"),
    "down": ("down", "downward", "downwards", "lower", "low"),
    "raise": ("lift", "raise", "elevate", "hoist"),
    "lower": ("lower", "drop", "descend", "sink"),
    "high": ("high", "tall", "elevated", "raised"),
    "low": ("low", "near", "close", "lowered"),
    "open": ("open", "opened", "pulled out", "ajar"),
    "closed": ("closed", "shut", "pushed in"),
    "on": ("on", "lit", "burning", "hot"),
    "off": ("off", "unlit", "dark", "cold"),
    "front": ("in front of", "before", "ahead of", "at the front of"),
    "behind": ("behind", "at the back of", "beyond", "to the rear of"),
    "left": ("left", "leftward", "to the left"),
    "right": ("right", "rightward", "to the right"),
    "forward": ("forward", "forwards", "away", "ahead"),
    "backward": ("backward", "backwards", "back", "toward the robot"),
}

#: Pairs of concepts that are opposites; the corpus states the contrasts explicitly.
OPPOSITES: tuple[tuple[str, str], ...] = (
    ("fast", "slow"),
    ("fast_adj", "slow_adj"),
    ("up", "down"),
    ("raise", "lower"),
    ("high", "low"),
    ("open", "closed"),
    ("on", "off"),
    ("front", "behind"),
    ("left", "right"),
    ("forward", "backward"),
)

AGENTS = ("the gripper", "the arm", "the robot", "the hand", "the robot arm", "the end effector")
MOTION_VERBS = ("moves", "goes", "travels", "slides", "heads")
OBJECTS = ("the bowl", "the plate", "the drawer", "the stove", "the knob", "the cabinet", "the ketchup")

# Paraphrases of each task's verb phrase, so the instruction meaning is carried by several wordings.
TASK_PARAPHRASES: dict[str, tuple[str, ...]] = {
    "open_drawer": (
        "open the top drawer of the cabinet",
        "open the drawer",
        "pull the top drawer open",
        "pull out the drawer of the cabinet",
        "slide the top drawer open",
    ),
    "close_drawer": (
        "close the top drawer of the cabinet",
        "close the drawer",
        "push the top drawer shut",
        "push in the drawer of the cabinet",
        "slide the top drawer closed",
    ),
    "stove_on": (
        "turn on the stove",
        "switch on the stove",
        "light the stove",
        "turn the stove knob on",
        "start the burner",
    ),
    "stove_off": (
        "turn off the stove",
        "switch off the stove",
        "put out the stove",
        "turn the stove knob off",
        "stop the burner",
    ),
    "bowl_on_plate": (
        "put the bowl on the plate",
        "place the bowl on the plate",
        "set the bowl onto the plate",
        "move the bowl on top of the plate",
    ),
    "bowl_front_of_plate": (
        "put the bowl in front of the plate",
        "place the bowl before the plate",
        "set the bowl ahead of the plate",
        "move the bowl to the front of the plate",
    ),
    "bowl_behind_plate": (
        "put the bowl behind the plate",
        "place the bowl behind the plate",
        "set the bowl at the back of the plate",
        "move the bowl to the rear of the plate",
    ),
}

SCENE_STATES: tuple[tuple[str, str], ...] = (
    ("the drawer", "open"),
    ("the drawer", "closed"),
    ("the top drawer", "open"),
    ("the top drawer", "closed"),
    ("the stove", "on"),
    ("the stove", "off"),
    ("the burner", "on"),
    ("the burner", "off"),
    ("the gripper", "open"),
    ("the gripper", "closed"),
)


def _pick(rng: random.Random, concept: str) -> str:
    return rng.choice(SYNONYMS[concept])


def _speed(rng: random.Random) -> tuple[str, str]:
    """A speed concept ("fast"/"slow") and one of its adverbs."""
    concept = rng.choice(("fast", "slow"))
    return concept, _pick(rng, concept)


def _exact_instructions() -> list[str]:
    """Every task instruction in every style, exactly as the env phrases it."""
    return [T.instruction_for(task, style) for task in T.TASKS for style in T.styles_for(task)]


def _paraphrased_instruction(rng: random.Random) -> str:
    task = rng.choice(sorted(TASK_PARAPHRASES))
    phrase = rng.choice(TASK_PARAPHRASES[task])
    form = rng.randrange(5)
    _, adverb = _speed(rng)
    if form == 0:
        return f"{phrase} {adverb}"
    if form == 1:
        return f"{adverb} {phrase}"
    if form == 2:
        return f"please {phrase} {adverb}"
    if form == 3 and T.get_task(task).has_height_style:
        height = rng.choice(("high", "low"))
        carry = "lifting it" if height == "high" else "keeping it"
        return f"{phrase} {adverb}, {carry} {_pick(rng, height)}"
    return f"{phrase}"


def _motion(rng: random.Random) -> str:
    concept, adverb = _speed(rng)
    direction = _pick(rng, rng.choice(("up", "down", "left", "right", "forward", "backward")))
    agent, verb = rng.choice(AGENTS), rng.choice(MOTION_VERBS)
    adjective = _pick(rng, "fast_adj" if concept == "fast" else "slow_adj")
    form = rng.randrange(6)
    if form == 0:
        return f"{agent} {verb} {direction} {adverb}"
    if form == 1:
        return f"{agent} is moving {direction} {adverb}"
    if form == 2:
        return f"{agent} makes a {adjective} motion {direction}"
    if form == 3:
        return f"move {direction} {adverb}"
    if form == 4:
        lift = _pick(rng, rng.choice(("raise", "lower")))
        return f"{lift} {rng.choice(OBJECTS)} {adverb}"
    return f"{adverb} {agent} {verb} {direction}"


def _scene(rng: random.Random) -> str:
    thing, concept = rng.choice(SCENE_STATES)
    state = _pick(rng, concept)
    form = rng.randrange(4)
    if form == 0:
        return f"{thing} is {state}"
    if form == 1:
        return f"now {thing} is {state}"
    if form == 2:
        return f"the bowl is {_pick(rng, rng.choice(('front', 'behind')))} the plate"
    height = rng.choice(("high", "low"))
    return f"the bowl is held {_pick(rng, height)} above the table"


def _similarity(rng: random.Random) -> str:
    concept = rng.choice(sorted(SYNONYMS))
    a, b = rng.sample(SYNONYMS[concept], 2) if len(SYNONYMS[concept]) > 1 else (SYNONYMS[concept][0],) * 2
    form = rng.randrange(3)
    if form == 0:
        return f"{a} means {b}"
    if form == 1:
        return f"{a} is like {b}"
    return f"{a} and {b} are the same"


def _contrast(rng: random.Random) -> str:
    first, second = rng.choice(OPPOSITES)
    if rng.random() < 0.5:
        first, second = second, first
    a, b = _pick(rng, first), _pick(rng, second)
    form = rng.randrange(3)
    if form == 0:
        return f"{a} is the opposite of {b}"
    if form == 1:
        return f"not {a} but {b}"
    return f"{a} and {b} are different"


def _task_story(rng: random.Random) -> str:
    """A short narrative that ties an instruction to the motion and the resulting scene."""
    task = rng.choice(sorted(TASK_PARAPHRASES))
    concept, adverb = _speed(rng)
    result = {
        "open_drawer": "the drawer is open",
        "close_drawer": "the drawer is closed",
        "stove_on": "the stove is on",
        "stove_off": "the stove is off",
        "bowl_on_plate": "the bowl is on the plate",
        "bowl_front_of_plate": "the bowl is in front of the plate",
        "bowl_behind_plate": "the bowl is behind the plate",
    }[task]
    agent = rng.choice(AGENTS)
    return f"{rng.choice(TASK_PARAPHRASES[task])} {adverb} . {agent} moves {adverb} and {result}"


GENERATORS: tuple[tuple[Callable[[random.Random], str], float], ...] = (
    (_paraphrased_instruction, 0.25),
    (_motion, 0.25),
    (_scene, 0.12),
    (_similarity, 0.12),
    (_contrast, 0.1),
    (_task_story, 0.16),
)


def build_corpus(seed: int = 0, n_sentences: int = 20_000, exact_repeats: int = 20) -> list[str]:
    """Sentences (lower case, space separated) for language pretraining; same seed, same corpus.

    The exact env instructions are repeated ``exact_repeats`` times so every instruction word is
    frequent; the rest are drawn from the template generators with the weights in GENERATORS.
    """
    rng = random.Random(seed)
    generators, weights = zip(*GENERATORS)
    sentences = _exact_instructions() * exact_repeats
    sentences += [rng.choices(generators, weights)[0](rng) for _ in range(n_sentences)]
    rng.shuffle(sentences)
    return sentences


def vocabulary_words() -> Sequence[str]:
    """Every word any generator can emit (used to check coverage of the tokenizer)."""
    words: set[str] = set()
    pieces = [
        *(w for ws in SYNONYMS.values() for w in ws),
        *AGENTS,
        *MOTION_VERBS,
        *OBJECTS,
        *(p for ps in TASK_PARAPHRASES.values() for p in ps),
        *_exact_instructions(),
    ]
    for piece in pieces:
        words.update(piece.replace(",", " , ").split())
    return sorted(words)
