"""Named random streams: every seed of a run derives from the protocol's ``seed`` and a name.

``seed_for("oh_finetune", seed, step=3)`` is the seed of the Oh baseline's fine-tuning on step 3
of a run seeded ``seed``: a ``numpy.random.SeedSequence`` over (the stream's number, the run's
seed, the indices in the order given), reduced to 31 bits. Streams are independent by
construction (no ``seed + 7 + i`` offsets that can collide), a piece of work draws the same
numbers whichever process runs it and in whatever order, and a resumed run trains what an
uninterrupted one would. The data side seeds its engines and policies the same way
(data/datasets.py, streams 1 and 2).

The global torch generator is seeded only here (:func:`seed_torch`): module initialisation and
a model's own sampling (the VAE's reparameterisation) draw from it; shuffles take their own
:func:`generator`.
"""

from __future__ import annotations

import numpy as np
import torch

from tem_continual.errors import TemContinualError

# Stream numbers are part of the results: never renumber one, only add new ones.
# 1 and 2 are the data side's (exploring episodes, test-trajectory policies).
STREAMS: dict[str, int] = {
    "explore": 3,  # the D_T of environment ``env`` (index in the sequence)
    "tem_init": 10,  # TEM's initial weights
    "phase1": 11,  # phase I: batches and the reparameterisation noise
    "phase2": 12,  # phase II: batches
    "phase1_family": 16,  # phase I's pass over a family of looks: batches, partners, noise
    "phase1_align": 17,  # the alignment stage before it (training.phase1.align_epochs)
    "phase1_localiser": 18,  # the edge localiser after it (model.localiser: edges)
    "adapt": 13,  # a target's head (``step``)
    "adversarial_init": 14,  # the discriminators of ``adapt.method: adversarial``
    "adversarial_batches": 15,  # their augmented target batches
    "oh_source": 20,  # the Oh baseline on the source
    "oh_finetune": 21,  # its fine-tuning on target ``step``
    "oh_full": 22,  # oh_full (scratch) on target ``step``
    "oh_budget": 23,  # the adaptation sweep's Oh model fine-tuned on ``budget`` transitions
    "curriculum_stage": 24,  # stage ``stage`` of an Oh curriculum
    "alignment": 30,  # the chance permutation of the alignment diagnostic
    "family_look": 40,  # look ``look`` of a family drawn with the family's seed
    "unseen_look": 41,  # look ``look`` of evaluation.unseen_looks (never a family's)
    "decoder_probe": 50,  # benchmarks/decoder_probe.py: a stored core's retrained decoder
}


def seed_for(stream: str, seed: int, **index: int) -> int:
    """The 31-bit seed of ``stream`` in a run seeded ``seed`` at ``index`` (e.g. ``step=2``)."""
    try:
        number = STREAMS[stream]
    except KeyError:
        raise TemContinualError(
            f"unknown random stream {stream!r} (known: {', '.join(sorted(STREAMS))})"
        ) from None
    values = [number, int(seed), *(int(v) for v in index.values())]
    if any(v < 0 for v in values):
        raise TemContinualError(f"seed_for({stream!r}): seeds and indices must be >= 0")
    state = np.random.SeedSequence(values).generate_state(1, dtype=np.uint32)
    return int(state[0]) & 0x7FFFFFFF


def seed_torch(seed: int) -> None:
    """Seed torch's global generator (initialisation, a model's own sampling)."""
    torch.manual_seed(seed)


def generator(seed: int) -> torch.Generator:
    """A private torch generator (shuffles, permutations) that leaves the global one alone."""
    return torch.Generator().manual_seed(seed)
