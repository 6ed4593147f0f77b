"""One training loop for every phase: TEM phase I and II, the Oh curriculum, fine-tuning.

A phase hands in what differs: a loss function of a minibatch of dataset indices, the trainable
parameters, the number of samples, and the optimiser settings. The loop owns everything else:
seeding (seeds.py: the global generator for the model's own sampling, a private one for
the shuffle, so a run is bit-for-bit repeatable on CPU for a seed and thread count), freezing
every other parameter of the model for the run, fused Adam with a one-cycle or constant
learning rate, a tqdm progress bar and the loss history. The loop reads losses back from the
device in batches (``SYNC_EVERY``), so a GPU is never made to wait once per update.
"""

from __future__ import annotations

import contextlib
import contextvars
import math
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field

import torch
from torch import nn
from tqdm import tqdm

from tem_continual.errors import TemContinualError
from tem_continual.seeds import generator as seeded_generator
from tem_continual.seeds import seed_torch
from tem_continual.training import resume
from tem_continual.typed import JsonObject

Terms = dict[str, float | torch.Tensor]
"""Named terms of a loss for logging: floats, or detached 0-d tensors on the model's device."""
LossFn = Callable[[torch.Tensor], tuple[torch.Tensor, Terms]]
"""Maps a minibatch of sample indices (B,) to (scalar loss, named terms for logging)."""

_UPDATE: contextvars.ContextVar[int] = contextvars.ContextVar("update", default=0)


def current_update() -> int:
    """The index of the update the running :func:`train` call is computing (0 outside one).

    A loss whose shape changes over training (phase II's growing unroll) reads it here rather
    than counting its own calls, so a run resumed from an epoch checkpoint goes on where the
    interrupted one was."""
    return _UPDATE.get()


#: Losses and terms are read back from the device once per this many updates, not every update:
#: on a GPU each read waits for the queued kernels, which would starve it of work.
SYNC_EVERY = 25


@dataclass
class History:
    """What a run of :func:`train` did: losses per step, mean terms per epoch, time taken."""

    desc: str
    steps: list[float] = field(default_factory=list)
    epochs: list[dict[str, float]] = field(default_factory=list)
    samples: int = 0
    seconds: float = 0.0

    @property
    def samples_per_second(self) -> float:
        return self.samples / self.seconds if self.seconds > 0 else 0.0

    def to_dict(self) -> JsonObject:
        return {
            "desc": self.desc,
            "epochs": self.epochs,
            "samples": self.samples,
            "seconds": round(self.seconds, 3),
            "samples_per_second": round(self.samples_per_second, 2),
        }


def shuffled_batches(n: int, batch_size: int, generator: torch.Generator) -> Iterator[torch.Tensor]:
    """One epoch of index minibatches over range(n), in the order ``generator`` draws."""
    order = torch.randperm(n, generator=generator)
    for start in range(0, n, batch_size):
        yield order[start : start + batch_size]


def adam(params: Sequence[nn.Parameter], lr: float, **kw: object) -> torch.optim.Adam:
    """Adam with the fused kernel for parameters on CPU or CUDA (the devices checked here).

    The default on CPU updates one tensor at a time: for the Oh baseline's 19 M parameters that
    was 56 ms an update against 9 ms fused (2 threads, this machine), about a tenth of its
    training time. The fused update is elementwise, so it stays deterministic on CPU.
    """
    params = list(params)
    devices = {p.device.type for p in params}
    fused = devices <= {"cpu", "cuda"} and all(p.dtype.is_floating_point for p in params)
    # None, not False, where not fused: False would also rule out torch's foreach default
    return torch.optim.Adam(params, lr=lr, fused=fused or None, **kw)  # type: ignore[arg-type]


@contextlib.contextmanager
def channels_last(model: nn.Module | None):
    """Within the block, 4-d weights are in channels-last layout (faster convolutions on CPU:
    ~1.3x for TEM's abstractor here); afterwards they are contiguous again, as storage expects.
    Parameter objects stay the same, so an optimiser built inside the block keeps working."""
    if model is None:
        yield
        return
    model.to(memory_format=torch.channels_last)
    try:
        yield
    finally:
        model.to(memory_format=torch.contiguous_format)


@contextlib.contextmanager
def only_trainable(model: nn.Module | None, params: Sequence[nn.Parameter]):
    """Within the block, every parameter of ``model`` not in ``params`` has requires_grad off.

    Frozen parts then get no weight gradients (gradients still flow *through* them to earlier
    trainable parts or inputs, as L_raw flows through the frozen decoder in phase II).
    """
    if model is None:
        yield
        return
    keep = {id(p) for p in params}
    saved = [(p, p.requires_grad) for p in model.parameters()]
    try:
        for p, _ in saved:
            p.requires_grad_(id(p) in keep)
        yield
    finally:
        for p, flag in saved:
            p.requires_grad_(flag)


def cycled(loss_fn: LossFn, n: int, samples_per_epoch: int) -> tuple[LossFn, int]:
    """``loss_fn`` over ``n`` samples as an epoch of ``max(n, samples_per_epoch)`` draws: a small
    data budget cycles through its samples, so it gets as many updates per epoch as a full one
    (the same update count for every budget; a small budget must not mean little training)."""
    per_epoch = max(n, samples_per_epoch)
    if per_epoch == n:
        return loss_fn, n
    return (lambda idx: loss_fn(idx % n)), per_epoch


def train(
    loss_fn: LossFn,
    params: Sequence[nn.Parameter],
    n_samples: int,
    *,
    epochs: int,
    batch_size: int,
    lr: float,
    schedule: str = "onecycle",
    seed: int = 0,
    model: nn.Module | None = None,
    desc: str = "train",
    progress: bool = True,
    grad_clip: float | None = None,
    threads: int | None = None,
) -> History:
    """Minimise ``loss_fn`` over ``epochs`` shuffled passes of ``n_samples`` samples.

    ``params`` are the trainable parameters; when ``model`` is given, all its other parameters
    are frozen for the run (and restored after), and its convolution weights are channels-last
    for the run. ``schedule`` is ``"onecycle"`` (Smith's one
    cycle to peak ``lr``) or ``"constant"``. ``threads`` sets torch's intra-op threads (default:
    leave torch's choice, one per physical core). Returns the :class:`History`.
    """
    history = History(desc)
    params = [p for p in params]
    if not params:
        raise TemContinualError(f"{desc}: no trainable parameters")
    if epochs <= 0 or n_samples <= 0:
        return history
    if threads is not None:
        torch.set_num_threads(threads)
    seed_torch(seed)
    generator = seeded_generator(seed)
    optimiser = adam(params, lr)
    per_epoch = math.ceil(n_samples / batch_size)
    total = epochs * per_epoch
    scheduler: torch.optim.lr_scheduler.LRScheduler | None = None
    if schedule == "onecycle" and total >= 4:
        scheduler = torch.optim.lr_scheduler.OneCycleLR(
            optimiser, max_lr=lr, total_steps=total, pct_start=0.3
        )
    elif schedule not in ("onecycle", "constant"):
        raise TemContinualError(f"{desc}: unknown schedule {schedule!r}")
    checkpoint = resume.for_call(
        desc,
        {"desc": desc, "samples": n_samples, "epochs": epochs, "batch_size": batch_size,
         "lr": lr, "schedule": schedule, "seed": seed, "grad_clip": grad_clip,
         "shapes": [list(p.shape) for p in params]},
    )  # fmt: skip
    start = time.perf_counter()
    updates, first = 0, 0
    with only_trainable(model, params), channels_last(model):
        restored = checkpoint and checkpoint.restore(params, optimiser, scheduler, generator)
        if restored:
            first, updates = restored.epochs, restored.updates
            history.steps, history.epochs = restored.steps, restored.epoch_terms
            history.samples = restored.samples
            start -= restored.seconds
        bar = tqdm(
            total=total, initial=first * per_epoch, desc=desc, disable=not progress,
            leave=False, dynamic_ncols=True,
        )  # fmt: skip
        for epoch in range(first, epochs):
            sums: dict[str, float] = {}
            count = 0
            pending: list[tuple[torch.Tensor, Terms, int]] = []
            for idx in shuffled_batches(n_samples, batch_size, generator):
                token = _UPDATE.set(updates + len(pending))
                try:
                    loss, terms = loss_fn(idx)
                finally:
                    _UPDATE.reset(token)
                optimiser.zero_grad(set_to_none=True)
                loss.backward()
                if grad_clip is not None:
                    nn.utils.clip_grad_norm_(params, grad_clip)
                optimiser.step()
                if scheduler is not None:
                    scheduler.step()
                # detached: a term that kept its graph would hold SYNC_EVERY graphs alive
                kept = {k: v.detach() if torch.is_tensor(v) else v for k, v in terms.items()}
                pending.append((loss.detach(), kept, len(idx)))
                bar.update(1)
                if len(pending) == SYNC_EVERY:
                    count += _log(pending, history, sums, updates, desc, bar)
                    updates += len(pending)
                    pending = []
            if pending:
                count += _log(pending, history, sums, updates, desc, bar)
                updates += len(pending)
            history.epochs.append({k: v / count for k, v in sums.items()})
            history.samples += count
            if checkpoint is not None:
                done = resume.Restored(
                    epochs=epoch + 1, updates=updates, steps=history.steps,
                    epoch_terms=history.epochs, samples=history.samples,
                    seconds=time.perf_counter() - start,
                )  # fmt: skip
                checkpoint.save(params, optimiser, scheduler, generator, done)
    history.seconds = time.perf_counter() - start
    bar.close()
    return history


def _log(
    pending: list[tuple[torch.Tensor, Terms, int]],
    history: History,
    sums: dict[str, float],
    done: int,
    desc: str,
    bar: tqdm,
) -> int:
    """Read back a run of updates' losses and terms in one transfer, refuse a non-finite loss,
    and add them to ``history`` and the epoch's ``sums``; returns the samples they covered."""
    device = pending[0][0].device
    # float64 on the loss's device: one transfer, and each value exactly what float() would give
    tensors = [
        t.reshape(()).to(device=device, dtype=torch.float64)
        for loss, terms, _ in pending
        for t in (loss, *terms.values())
        if isinstance(t, torch.Tensor)
    ]
    values = iter(torch.stack(tensors).tolist() if tensors else [])
    samples = 0
    for i, (_, terms, b) in enumerate(pending):
        value = next(values)
        if not math.isfinite(value):
            raise TemContinualError(
                f"{desc}: loss became {value} at update {done + i + 1} (a diverging run, or "
                "non-finite inputs)"
            )
        read = {k: next(values) if torch.is_tensor(v) else float(v) for k, v in terms.items()}
        history.steps.append(value)
        samples += b
        for k, v in {"loss": value, **read}.items():
            sums[k] = sums.get(k, 0.0) + v * b
    bar.set_postfix(loss=f"{history.steps[-1]:.4g}")
    return samples
