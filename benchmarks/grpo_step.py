"""One GRPO iteration of the Cosmos-Predict2-2B world model at the paper's scale, on one GPU (issue 10).

The 2B architecture with random weights, 480 x 640, 13 frames (4 latent frames), ``G = 8`` rollouts
of one context, 35 SDE steps, the first 21 trained (paper Table 5), a stand-in evaluator of negligible
cost. Precision (CUDA): the module's weights are bf16 everywhere they compute (the rollout, the
update's forward and backward, the frozen reference), with no autocast; the optimizer holds fp32
master weights, fp32 gradient sums (each bf16 gradient is added into them as backward produces it)
and fused AdamW states (``MasterWeights``). SDPA attention on the fused kernel measured fastest at the
model's shape (flash / cuDNN / mem-efficient, never the math path), activation checkpointing of the
blocks in the update only, the reference forward under ``no_grad``, the Wan2.1 VAE (bf16) for context
encoding and rollout decoding. Measured:

- seconds of the rollout phase (sampling + VAE) and of the update phase (21 trained steps, their
  backward, the optimizer step), and peak GPU memory of each;
- the model FLOP utilisation of each: transformer FLOPs (``rlwg.models.cosmos.transformer_flops``,
  forward ``F``, backward ``2F``, checkpoint recompute not counted; also the hardware count with it)
  over the phase's time, against the bf16 matrix-product rate measured in the same run;
- the straightforward update that keeps the graph of all trained steps and backpropagates once
  (the paper's description): its peak memory, or the step at which it runs out of memory;
- a profile of one rollout step and one trained step (top kernels by GPU time, grouped);
- host synchronisations per step (CUDA's sync debug mode over the warm-ups).
- with ``--update-variants SPEC[,SPEC...]`` (e.g. ``mb2:ck0,mb4:ck14,mb8:ck28:compile``: micro-batch,
  how many of the first blocks are activation-checkpointed, ``torch.compile``d blocks), after the
  profile and before the keep-all-graph update: the baseline setting and each variant on the same
  trajectory, one warm trained step (``compile_s``) and ``--variant-steps`` timed ones, the projected
  update (trained steps x median step + optimizer step) and its MFU, peak memory, or the step at which
  it ran out of memory; ``--compile-rollout-steps K`` also times K rollout-step forwards eager vs
  compiled.

The update here backpropagates every trained step as soon as its loss exists (what
``GRPOModule.update_policy`` does): the summed loss of eq. 11 is a sum over steps, so the gradient is the
same as the keep-all-graph version while only one step's graph is alive.

``--budget-s`` bounds the whole process: phases that would not fit are skipped, and at the budget a
timer stops the run; either way the results so far are printed and written (``"complete": false``).

    python benchmarks/grpo_step.py --budget-s 330 --out results/   # the paper's scale, CUDA
    python benchmarks/grpo_step.py --tiny --out /tmp/tiny          # tiny config on the CPU (seconds)
    python benchmarks/grpo_step.py --tiny --update-variants mb2:ck0,mb4:ck1:compile --variant-steps 2
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

START = time.monotonic()  # the budget counts from here (imports included)

# `python benchmarks/grpo_step.py` puts benchmarks/ first on sys.path, where benchmarks/kernels.py would
# shadow the PyPI package `kernels` that transformers' hub integration imports (through diffusers' peft
# loader) and break `import diffusers`; the repository root goes there instead.
_HERE, _ROOT = Path(__file__).resolve().parent, Path(__file__).resolve().parents[1]
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]
if str(_ROOT) not in sys.path:
    sys.path.insert(0, str(_ROOT))

import argparse  # noqa: E402
import contextlib  # noqa: E402
import copy  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import re  # noqa: E402
import signal  # noqa: E402
import statistics  # noqa: E402
import traceback  # noqa: E402
import warnings  # noqa: E402
from collections import Counter  # noqa: E402
from dataclasses import dataclass  # noqa: E402

import torch  # noqa: E402

from rlwg.diffusion import predict, recompute_transition, rollout  # noqa: E402
from rlwg.models.cosmos import (  # noqa: E402
    COSMOS_PRESETS,
    CosmosActionWorldModel,
    WanAutoencoder,
    transformer_flops,
)
from rlwg.rewards.advantage import group_advantages  # noqa: E402
from rlwg.training.grpo_loss import GRPOStepLoss, num_trained_steps  # noqa: E402


@dataclass
class Setting:
    preset: str
    vae: str
    H: int
    W: int
    T: int = 13
    group_size: int = 8
    num_steps: int = 35
    timestep_fraction: float = 0.6
    eta: float = 1.0
    kl_beta: float = 0.04
    clip_range: float = 1e-4
    micro_batch: int = 8
    # How many transformer blocks the update checkpoints (the first ones; None: all). The blocks that are
    # not checkpointed are the last ones: their backward runs first, so their kept activations are
    # freed before the first recompute of a checkpointed block (they never stack with it).
    checkpoint_blocks: int | None = None
    # ``torch.compile`` each transformer block (one compiled code object shared by all blocks).
    compile_blocks: bool = False


PAPER = Setting(preset="cosmos_predict2_2b", vae="wan2.1", H=480, W=640)
TINY = Setting(preset="cosmos_tiny", vae="wan_tiny", H=64, W=64, group_size=4, num_steps=6, micro_batch=4)


class OutOfBudget(BaseException):
    """The ``--budget-s`` timer fired, or a phase stopped itself because the budget is spent.

    A ``BaseException``: the timer can fire inside library code (``torch.compile``'s tracing and code
    generation) that catches ``Exception`` broadly and would otherwise swallow the stop.
    """


class Budget:
    """Seconds left of ``--budget-s`` (counted from process start); ``None`` means unbounded."""

    def __init__(self, seconds: float | None):
        self.seconds = seconds

    def left(self) -> float:
        if self.seconds is None:
            return float("inf")
        return self.seconds - (time.monotonic() - START)

    def arm(self) -> None:
        """A hard stop at the budget: SIGALRM raises ``OutOfBudget`` in the main thread."""
        if self.seconds is None:
            return

        def fire(signum, frame):
            raise OutOfBudget("the --budget-s timer fired")

        signal.signal(signal.SIGALRM, fire)
        signal.setitimer(signal.ITIMER_REAL, max(self.left(), 1e-3))

    def disarm(self) -> None:
        if self.seconds is not None:
            signal.setitimer(signal.ITIMER_REAL, 0)


class Clock:
    """Wall time of a region, with the device drained at both ends."""

    def __init__(self, device: torch.device):
        self.device = device

    def sync(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    @contextlib.contextmanager
    def __call__(self, out: dict, key: str):
        self.sync()
        if self.device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(self.device)
        start = time.perf_counter()
        yield
        self.sync()
        out[key + "_s"] = time.perf_counter() - start
        if self.device.type == "cuda":
            out[key + "_peak_gb"] = torch.cuda.max_memory_allocated(self.device) / 1e9


class TimedAutoencoder:
    """The VAE with its encode/decode time recorded, so the rollout phase can be split.

    ``decode`` runs ``batch`` rollouts at a time (all of them by default); when a batched decode
    runs out of memory it falls back to one at a time and remembers that.
    """

    def __init__(self, ae: WanAutoencoder, clock: Clock, batch: int | None = None):
        self.ae, self.clock, self.seconds, self.batch = ae, clock, 0.0, batch

    def latent_shape(self, T, H, W):
        return self.ae.latent_shape(T, H, W)

    def _timed(self, fn, x):
        self.clock.sync()
        start = time.perf_counter()
        out = fn(x)
        self.clock.sync()
        self.seconds += time.perf_counter() - start
        return out

    def encode(self, video):  # (B, T, 3, H, W) -> (B, C, T', h, w)
        return self._timed(self.ae.encode, video)

    def _decode(self, latent):  # (N, C, T', h, w) -> (N, T, 3, H, W)
        b = self.batch or latent.shape[0]
        try:
            return torch.cat([self.ae.decode(latent[i : i + b]) for i in range(0, latent.shape[0], b)])
        except torch.OutOfMemoryError:
            if b == 1:
                raise
        torch.cuda.empty_cache()  # outside the except block: the failed decode's frames are gone
        self.batch = 1
        return self._decode(latent)

    def decode(self, latent):
        return self._timed(self._decode, latent)


class MasterWeights:
    """fp32 master weights, fp32 gradient sums and AdamW for the (bf16) parameters of a module.

    The module keeps computing in its own dtype. A post-accumulate-grad hook adds each parameter's
    gradient into its fp32 sum as soon as backward has produced it and frees it, so the gradients of
    the 21 separately back-propagated trained steps add up in fp32 and no bf16 gradient outlives its
    backward. ``step`` runs AdamW on the fp32 masters, copies them back into the module's parameters
    and zeroes the sums. With fp32 parameters (the CPU run) the same path holds an fp32 copy.
    """

    def __init__(self, params: list[torch.nn.Parameter], *, fused: bool, **adamw):
        self.params = list(params)
        self.master = [torch.nn.Parameter(p.detach().float().clone()) for p in self.params]
        for m in self.master:
            m.grad = torch.zeros_like(m)
        self.opt = torch.optim.AdamW(self.master, fused=fused, **adamw)
        self.handles = [
            p.register_post_accumulate_grad_hook(self._hook(m)) for p, m in zip(self.params, self.master)
        ]

    @staticmethod
    def _hook(master: torch.nn.Parameter):
        def add_into_master(p: torch.Tensor) -> None:
            master.grad.add_(p.grad)
            p.grad = None

        return add_into_master

    def grads(self) -> list[torch.Tensor]:
        """The fp32 gradient sums, one per parameter."""
        return [m.grad for m in self.master]

    @torch.no_grad()
    def step(self) -> None:
        self.opt.step()
        torch._foreach_copy_(self.params, self.master)
        self.zero_grad()

    @torch.no_grad()
    def zero_grad(self) -> None:
        torch._foreach_zero_(self.grads())
        for p in self.params:
            p.grad = None

    def state_bytes(self) -> int:
        """Bytes of the masters, their gradient sums and the AdamW moments (allocated after one step)."""
        n = sum(m.numel() for m in self.master)
        return n * 4 * 4


def matmul_rate(device: torch.device, dtype: torch.dtype, m: int, k: int, n: int, reps: int) -> float:
    """Measured FLOP/s of an ``(m, k) @ (k, n)`` product on random data (median of ``reps`` timings)."""
    g = torch.Generator(device=device).manual_seed(1)
    a = torch.randn(m, k, device=device, dtype=dtype, generator=g)
    b = torch.randn(k, n, device=device, dtype=dtype, generator=g)
    for _ in range(3):
        a @ b
    times = []
    for _ in range(reps):
        if device.type == "cuda":
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            a @ b
            end.record()
            end.synchronize()
            times.append(start.elapsed_time(end) / 1e3)
        else:
            t0 = time.perf_counter()
            a @ b
            times.append(time.perf_counter() - t0)
    times.sort()
    return 2 * m * k * n / times[len(times) // 2]


def pick_attention(device: torch.device, B: int, heads: int, L: int, d: int, out: dict):
    """The fused SDPA kernel that runs the model's attention shape fastest (forward + backward).

    Times flash, cuDNN and mem-efficient attention on bf16 ``(B, heads, L, d)`` views laid out as the
    model's (``(B, L, heads, d)`` transposed), checks each against flash (relative error under 2e-2),
    and returns a factory of ``sdpa_kernel`` contexts (one per ``with``: a context built by
    ``sdpa_kernel`` is a generator and enters once) that prefer the fastest and never fall back to math.
    """
    from torch.nn.attention import SDPBackend, sdpa_kernel

    fused = [SDPBackend.FLASH_ATTENTION, SDPBackend.CUDNN_ATTENTION, SDPBackend.EFFICIENT_ATTENTION]
    g = torch.Generator(device=device).manual_seed(2)
    q, k, v = (
        torch.randn(B, L, heads, d, device=device, dtype=torch.bfloat16, generator=g).transpose(1, 2)
        for _ in range(3)
    )
    grad = torch.randn(B, heads, L, d, device=device, dtype=torch.bfloat16, generator=g)
    flops_fwd = 4 * B * heads * L * L * d
    probe, ref = {}, None
    for backend in fused:
        name = backend.name.lower()
        try:
            with sdpa_kernel([backend]):
                qq, kk, vv = (t.detach().requires_grad_(True) for t in (q, k, v))
                timings = {"fwd": [], "fwd_bwd": []}
                for rep in range(6):
                    e = [torch.cuda.Event(enable_timing=True) for _ in range(3)]
                    e[0].record()
                    o = torch.nn.functional.scaled_dot_product_attention(qq, kk, vv)
                    e[1].record()
                    o.backward(grad)
                    e[2].record()
                    e[2].synchronize()
                    if rep >= 2:  # the first two are warm-ups
                        timings["fwd"].append(e[0].elapsed_time(e[1]) / 1e3)
                        timings["fwd_bwd"].append(e[0].elapsed_time(e[2]) / 1e3)
                    qq.grad = kk.grad = vv.grad = None
                o = o.detach().float()
            if ref is None:
                ref = o
            err = float((o - ref).norm() / ref.norm())
            fwd, both = sorted(timings["fwd"])[2], sorted(timings["fwd_bwd"])[2]
            probe[name] = {
                "fwd_ms": round(fwd * 1e3, 3),
                "fwd_bwd_ms": round(both * 1e3, 3),
                "fwd_tflops": round(flops_fwd / fwd / 1e12, 1),
                "fwd_bwd_tflops": round(3.5 * flops_fwd / both / 1e12, 1),  # backward ~ 2.5 forwards
                "rel_err_vs_flash": round(err, 5),
                "ok": err < 2e-2,
            }
        except Exception as err:  # a backend that does not run this shape here
            probe[name] = {"error": f"{type(err).__name__}: {str(err).splitlines()[0][:200]}"}
    del q, k, v, grad
    good = [b for b in fused if probe[b.name.lower()].get("ok")]
    if not good:
        out["attention"] = {"probe": probe, "chosen": "default (no fused kernel passed the probe)"}
        return contextlib.nullcontext
    best = min(good, key=lambda b: probe[b.name.lower()]["fwd_bwd_ms"])
    order = [best] + [b for b in good if b != best]
    out["attention"] = {"probe": probe, "chosen": best.name.lower(), "shape": [B, heads, L, d]}
    try:
        with sdpa_kernel(order, set_priority=True):
            pass
        return lambda: sdpa_kernel(order, set_priority=True)
    except TypeError:  # a torch without set_priority: only the chosen kernel
        return lambda: sdpa_kernel([best])


def stand_in_rewards(video: torch.Tensor) -> dict[str, torch.Tensor]:
    """A reward of negligible cost with spread within the group (the mean brightness of the rollout)."""
    return {"brightness": video.float().mean(dim=(1, 2, 3, 4))}  # (N,)


def step_loss(policy, reference, traj, k: int, rows: slice, advantages, s: Setting) -> torch.Tensor:
    """The library's per-step loss (``GRPOStepLoss``: eq. 11 plus ``beta`` KL) of step ``k`` for rollouts
    ``rows``, summed and scaled by ``1 / (N S_train)`` as ``GRPOModule`` scales it."""
    loss_fn = GRPOStepLoss(epsilon=s.clip_range, beta=s.kl_beta)
    idx = torch.arange(rows.start, rows.stop, device=traj.states.device)  # (n,)
    ks = torch.full_like(idx, k)  # (n,)
    terms = loss_fn(
        policy,
        traj,
        ks,
        idx,
        advantages[idx],
        reference=lambda tr, kk, rr: recompute_transition(reference, tr, kk, rr)[0],
    )
    N, S_train = traj.log_probs.shape[1], num_trained_steps(s.num_steps, s.timestep_fraction)
    return terms.loss.sum() / (N * S_train)


def backward_step(policy, reference, traj, k: int, advantages, s: Setting) -> None:
    """Back-propagate trained step ``k`` of all ``N`` rollouts, ``s.micro_batch`` rollouts at a time."""
    N = traj.log_probs.shape[1]
    for lo in range(0, N, s.micro_batch):
        step_loss(policy, reference, traj, k, slice(lo, min(N, lo + s.micro_batch)), advantages, s).backward()


def configure_blocks(policy, s: Setting) -> None:
    """Set ``policy``'s blocks for the update of ``s`` with the model's own options: checkpointing on, the
    first ``s.checkpoint_blocks`` blocks checkpointed (``None``: all), blocks compiled when
    ``s.compile_blocks`` (``CosmosActionWorldModel.configure_blocks``, which checks the range)."""
    policy.gradient_checkpointing = True
    policy.configure_blocks(checkpoint_blocks=s.checkpoint_blocks, compile_blocks=s.compile_blocks)


def restore_blocks(policy) -> None:
    """The default setting: every block checkpointed by the model, eager."""
    policy.gradient_checkpointing = True
    policy.configure_blocks(checkpoint_blocks=None, compile_blocks=False)


_VARIANT_TOKEN = re.compile(r"^(?:mb(?P<mb>\d+)|ck(?P<ck>\d+)|(?P<compile>compile))$")


def parse_variants(spec: str, base: Setting) -> list[tuple[str, Setting]]:
    """``"mb2:ck0,mb8:ck28:compile"`` -> ``[(name, setting), ...]`` derived from ``base``.

    ``mbN`` micro-batch ``N`` (default: the base's), ``ckK`` the first ``K`` blocks checkpointed
    (default: all), ``compile`` compiled blocks. Raises ``ValueError`` naming the bad part.
    """
    num_layers = COSMOS_PRESETS[base.preset]["num_layers"]
    variants = []
    for name in (part.strip() for part in spec.split(",")):
        if not name:
            raise ValueError(
                f"empty variant in {spec!r} (write SPEC[,SPEC...], e.g. mb2:ck0,mb8:ck28:compile)"
            )
        fields: dict = {}
        for token in name.split(":"):
            m = _VARIANT_TOKEN.match(token)
            if m is None:
                raise ValueError(
                    f"variant {name!r}: unknown part {token!r} (use mbN = micro-batch, ckK = checkpointed "
                    "blocks, compile = compiled blocks, joined by ':')"
                )
            key, value = next((k, v) for k, v in m.groupdict().items() if v is not None)
            if key in fields:
                raise ValueError(f"variant {name!r}: {key} given twice")
            fields[key] = value
        mb = int(fields.get("mb", base.micro_batch))
        ck = int(fields["ck"]) if "ck" in fields else None
        if not 1 <= mb <= base.group_size:
            raise ValueError(f"variant {name!r}: micro-batch must be in [1, G = {base.group_size}], got {mb}")
        if ck is not None and ck > num_layers:
            raise ValueError(f"variant {name!r}: ck{ck} but the model has {num_layers} blocks")
        setting = dataclasses.replace(
            base, micro_batch=mb, checkpoint_blocks=ck, compile_blocks="compile" in fields
        )
        variants.append((name, setting))
    return variants


def variant_name(s: Setting, num_layers: int) -> str:
    """The SPEC of a setting, e.g. ``mb8:ck28`` (the inverse of ``parse_variants`` for one entry)."""
    ck = num_layers if s.checkpoint_blocks is None else s.checkpoint_blocks
    return f"mb{s.micro_batch}:ck{ck}" + (":compile" if s.compile_blocks else "")


@contextlib.contextmanager
def guarded(res: dict, budget: Budget, what: str):
    """A measurement whose outcome goes into ``res["status"]``: ``ok``, ``oom at <where>``, ``failed at
    <where>: <error>`` (both swallowed, so the run goes on) or ``stopped by the budget at <where>``
    (re-raised as ``OutOfBudget``). Yields a dict whose ``"at"`` the body keeps up to date."""
    where = {"at": "warm step"}
    res["status"] = "ok"
    try:
        yield where
    except torch.OutOfMemoryError:
        res["status"] = f"oom at {where['at']}"
    except OutOfBudget:
        res["status"] = f"stopped by the budget at {where['at']}"
        raise
    except Exception as err:
        if budget.left() < 0:  # the timer fired inside a library that wrapped its exception
            res["status"] = f"stopped by the budget at {where['at']}"
            raise OutOfBudget(f"during {what} at {where['at']}") from err
        res["status"] = f"failed at {where['at']}: {type(err).__name__}: {str(err).splitlines()[0][:200]}"


def time_variant(
    policy,
    reference,
    traj,
    advantages,
    v: Setting,
    *,
    steps: int,
    attention,
    opt: MasterWeights,
    clock: Clock,
    budget: Budget,
    res: dict | None = None,
) -> dict:
    """One warm trained step (``compile_s``: compilation happens there) and ``steps`` timed trained steps
    of the update setting ``v`` on ``traj``; the gradients are discarded (no optimizer step).

    Returns ``ms_per_step`` (each timed step, CUDA events on the GPU), ``ms_per_step_median``,
    ``peak_gb`` (CUDA) and ``status``: ``ok``, ``oom at <step>``, ``failed: <error>``. Out-of-memory and
    other errors release the step's memory and return; the budget timer raises ``OutOfBudget`` (after
    writing its status). The entries go into ``res`` (a new dict by default), which is returned.
    """
    device = advantages.device
    cuda = device.type == "cuda"
    S_train = num_trained_steps(v.num_steps, v.timestep_fraction)
    res = {} if res is None else res
    try:
        with guarded(res, budget, "variant") as where:
            configure_blocks(policy, v)
            clock.sync()
            if cuda:
                torch.cuda.reset_peak_memory_stats(device)
            start = time.perf_counter()
            with attention():
                backward_step(policy, reference, traj, 0, advantages, v)
            clock.sync()
            res["compile_s"] = time.perf_counter() - start

            def mark():  # a CUDA event (no host sync in the loop), or the host clock on the CPU
                if not cuda:
                    return time.perf_counter()
                event = torch.cuda.Event(enable_timing=True)
                event.record()
                return event

            marks = [mark()]
            for i in range(steps):
                where["at"] = f"timed step {i + 1}"
                with attention():
                    backward_step(policy, reference, traj, (1 + i) % S_train, advantages, v)
                marks.append(mark())
            clock.sync()
            ms = [a.elapsed_time(b) if cuda else (b - a) * 1e3 for a, b in zip(marks, marks[1:])]
            res["ms_per_step"] = [round(x, 1) for x in ms]
            res["ms_per_step_median"] = statistics.median(ms) if ms else None
    finally:
        # After `guarded` handled the error: the failed step's frames (and their graphs) are gone.
        opt.zero_grad()
        restore_blocks(policy)
        if cuda:
            res["peak_gb"] = torch.cuda.max_memory_allocated(device) / 1e9
            torch.cuda.empty_cache()
    return res


def update(
    policy,
    reference,
    traj,
    advantages,
    s: Setting,
    *,
    keep_graph: bool,
    progress: list,
    budget=None,
    events=None,
) -> None:
    """Gradients of the trained steps; ``keep_graph`` holds every step's graph for one backward.

    ``progress`` gets the allocated GPU memory (GB) after each trained step's forward (and backward),
    so a run that runs out of memory still says how far it got and how fast its memory grew; a
    ``budget`` with no seconds left stops it (``OutOfBudget``); ``events`` gets a CUDA event per step
    (no host synchronisation in the loop).
    """
    N = traj.log_probs.shape[1]
    cuda = advantages.device.type == "cuda"
    total = None
    for k in range(num_trained_steps(s.num_steps, s.timestep_fraction)):
        if keep_graph:
            for lo in range(0, N, s.micro_batch):
                loss = step_loss(
                    policy, reference, traj, k, slice(lo, min(N, lo + s.micro_batch)), advantages, s
                )
                total = loss if total is None else total + loss
        else:
            backward_step(policy, reference, traj, k, advantages, s)
        progress.append(torch.cuda.memory_allocated(advantages.device) / 1e9 if cuda else 0.0)
        if events is not None:
            events.append(torch.cuda.Event(enable_timing=True))
            events[-1].record()
        if budget is not None and budget.left() < 0:
            raise OutOfBudget(f"stopped after trained step {k + 1}")
    if keep_graph:
        total.backward()


KERNEL_GROUPS = (
    ("attention", r"flash|fmha|attention|sdpa|cudnn_generated"),
    ("matmul", r"gemm|xmma|cutlass|nvjet|matmul|wgmma|sm90_|addmm|\bmm\b|linear"),
    ("norm", r"norm"),
    ("elementwise / reduce", r"elementwise|vectorized|unrolled|reduce|copy|fill|cat|index|where|mul|add"),
)


def _device_time(evt) -> float:
    for name in ("self_device_time_total", "self_cuda_time_total"):
        if hasattr(evt, name):
            return float(getattr(evt, name))
    return 0.0


def profile_summary(fn, device: torch.device, rows: int = 12) -> dict:
    """Top kernels by GPU time (CPU: top ops by self CPU time) of one call of ``fn``, and their groups."""
    activities = [torch.profiler.ProfilerActivity.CPU]
    if device.type == "cuda":
        activities.append(torch.profiler.ProfilerActivity.CUDA)
    clock = Clock(device)
    clock.sync()
    start = time.perf_counter()
    with torch.profiler.profile(activities=activities) as prof:
        fn()
        clock.sync()
    wall = time.perf_counter() - start
    events = prof.key_averages()
    if device.type == "cuda":
        cuda_type = torch.autograd.DeviceType.CUDA
        items = [(e.key, e.count, _device_time(e)) for e in events if e.device_type == cuda_type]
        if not items:  # a profiler that lists no kernel events: the ops with their own GPU time
            items = [(e.key, e.count, _device_time(e)) for e in events]
    else:
        items = [(e.key, e.count, float(e.self_cpu_time_total)) for e in events]
    items = [i for i in items if i[2] > 0]
    total_us = sum(i[2] for i in items) or 1.0
    items.sort(key=lambda i: -i[2])
    groups: Counter = Counter()
    for name, _, us in items:
        group = next((g for g, pat in KERNEL_GROUPS if re.search(pat, name, re.IGNORECASE)), "other")
        groups[group] += us
    return {
        "wall_ms_profiled": round(wall * 1e3, 2),
        "kernel_ms": round(total_us / 1e3, 2),
        "groups": {g: round(us / total_us, 4) for g, us in groups.most_common()},
        "top": [
            {"name": name[:120], "calls": calls, "ms": round(us / 1e3, 3), "share": round(us / total_us, 4)}
            for name, calls, us in items[:rows]
        ],
    }


@contextlib.contextmanager
def count_syncs(device: torch.device, out: dict, key: str):
    """Host synchronisations inside the block (CUDA's sync debug mode), counted per Python call site."""
    if device.type != "cuda":
        yield
        return
    sites: Counter = Counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        torch.cuda.set_sync_debug_mode("warn")
        try:
            yield
        finally:
            torch.cuda.set_sync_debug_mode(0)
    for w in caught:
        if "synchroniz" in str(w.message):
            sites[f"{Path(w.filename).name}:{w.lineno}"] += 1
    out[key] = {"total": sum(sites.values()), "sites": dict(sites.most_common(8))}


# Budget allowance for the first compilation of a block graph at one micro-batch (forward + backward).
COMPILE_ALLOWANCE_S = {"cuda": 90.0, "cpu": 30.0}


def run(
    s: Setting,
    device: torch.device,
    out: dict,
    *,
    naive: bool,
    profile: bool,
    save,
    budget: Budget,
    variants: list[tuple[str, Setting]] = (),
    variant_steps: int = 4,
    compile_rollout_steps: int = 0,
) -> dict:
    """The measurements, into ``out``; ``save(out)`` runs after each phase, so a later stop keeps the rest.

    ``variants`` (from ``parse_variants``) are update settings timed after the profile, each against the
    baseline ``s`` measured the same way first (``time_variant``), before the keep-all-graph update.
    ``compile_rollout_steps`` > 0 then times that many rollout steps (one transformer forward of the
    ``G`` rollouts, no grad) with eager and with compiled blocks (``time_rollout_steps``).
    """
    cuda = device.type == "cuda"
    seed = 0
    torch.manual_seed(seed)
    clock = Clock(device)
    out.update(
        setting=dataclasses.asdict(s),
        device=torch.cuda.get_device_name(device) if cuda else f"CPU ({platform.machine()})",
        torch=torch.__version__,
        cuda=torch.version.cuda,
        cudnn=torch.backends.cudnn.version() if cuda else None,
        complete=False,
    )
    try:
        import diffusers

        out["diffusers"] = diffusers.__version__
    except ImportError:  # pragma: no cover - rlwg.models.cosmos needs it
        pass
    if cuda:
        out["gpu_memory_gb"] = torch.cuda.get_device_properties(device).total_memory / 1e9
        torch.backends.cudnn.benchmark = True  # the VAE's 3D convolutions; the warm-up sees every shape
    phases = out.setdefault("phase_wall_s", {})
    mark = time.monotonic()

    def lap(name: str) -> None:
        nonlocal mark
        now = time.monotonic()
        phases[name] = round(now - mark, 2)
        mark = now

    dtype = "bfloat16" if cuda else None
    with torch.device(device):  # initialise the 2B weights on the GPU, not on the host's cores
        policy = CosmosActionWorldModel(s.preset, gradient_checkpointing=True, torch_dtype=dtype)
        ae = WanAutoencoder(s.vae, torch_dtype=dtype)
    reference = copy.deepcopy(policy).requires_grad_(False).eval()  # frozen, same (bf16) weights
    num_layers = len(policy.blocks)

    def home() -> None:
        """The blocks as the main setting ``s`` wants them (the variant phases restore the default)."""
        configure_blocks(policy, s)

    home()
    out["setting_spec"] = variant_name(s, num_layers)
    timed_ae = TimedAutoencoder(ae, clock)
    params = [p for m in policy.trainable_modules() for p in m.parameters() if p.requires_grad]
    opt = MasterWeights(params, fused=cuda, lr=1e-5, betas=(0.9, 0.99), weight_decay=0.1)
    out["parameters"] = sum(p.numel() for p in params)
    out["parameters_total"] = sum(p.numel() for p in policy.parameters())
    out["param_dtype"] = str(params[0].dtype).removeprefix("torch.")
    if cuda:
        out["static_gb_before_adamw_states"] = torch.cuda.memory_allocated(device) / 1e9
    lap("build")

    C, Tl, h, w = policy.latent_shape(s.T, s.H, s.W)
    cfg = COSMOS_PRESETS[s.preset]
    F_fwd = transformer_flops(cfg, Tl, h, w)  # one latent video
    S_train = num_trained_steps(s.num_steps, s.timestep_fraction)
    N = s.group_size
    L = Tl * (h // cfg["patch_size"][1]) * (w // cfg["patch_size"][2])
    D = cfg["num_attention_heads"] * cfg["attention_head_dim"]
    if cuda:
        out["matmul_tflops"] = matmul_rate(device, torch.bfloat16, 8192, 8192, 8192, 20) / 1e12
        # The MLP's up-projection at the model's shape: the rate its largest GEMMs can reach.
        out["matmul_model_shape_tflops"] = (
            matmul_rate(device, torch.bfloat16, s.micro_batch * L, D, int(cfg["mlp_ratio"] * D), 10) / 1e12
        )
        attention = pick_attention(
            device, s.micro_batch, cfg["num_attention_heads"], L, cfg["attention_head_dim"], out
        )
    else:
        out["matmul_tflops"] = matmul_rate(device, torch.float32, 1024, 1024, 1024, 5) / 1e12
        attention = contextlib.nullcontext
    out["tokens_per_video"] = L
    out["trained_steps"] = S_train
    out["flops_forward_per_video"] = F_fwd
    out["flops_rollout"] = s.num_steps * N * F_fwd
    out["flops_update"] = S_train * N * (3 + 1) * F_fwd  # policy forward + backward, reference forward
    checkpointed = num_layers if s.checkpoint_blocks is None else s.checkpoint_blocks
    # + the recompute of the checkpointed blocks' forwards (the blocks carry all but ~0.1 % of the FLOPs)
    out["flops_update_hardware"] = S_train * N * (4 + checkpointed / num_layers) * F_fwd
    lap("rates")
    save(out)

    g = torch.Generator().manual_seed(seed)
    context = torch.rand(1, 3, s.H, s.W, generator=g).to(device)
    actions = (torch.randn(1, s.T - 1, 6, generator=g) * 0.1).cumsum(1).to(device)

    def do_rollout(setting: Setting):
        with attention():
            return rollout(
                policy, timed_ae, context, actions, N, num_steps=setting.num_steps, eta=s.eta, seed=seed
            )

    # Warm-ups (kernels, allocator, cuDNN plans, AdamW states) on a 2-step schedule: same shapes, less time.
    warm = dataclasses.replace(s, num_steps=2)
    with count_syncs(device, out, "host_syncs_warmup_rollout_2_steps"):
        warm_traj = do_rollout(warm)
    out["vae_decode_batch"] = timed_ae.batch or N
    lap("warmup_rollout")
    timed_ae.seconds = 0.0
    with clock(out, "rollout"):
        traj = do_rollout(s)
    out["rollout_vae_s"] = timed_ae.seconds
    advantages, _ = group_advantages(stand_in_rewards(traj.video), N)  # (N,) eq. 10
    advantages = advantages.to(device)
    rate = out["matmul_tflops"] * 1e12
    sampling_s = out["rollout_s"] - out["rollout_vae_s"]
    out["mfu_rollout"] = out["flops_rollout"] / sampling_s / rate
    out["mfu_rollout_incl_vae"] = out["flops_rollout"] / out["rollout_s"] / rate
    out["rollout_step_ms"] = sampling_s / s.num_steps * 1e3
    lap("rollout")
    save(out)

    def do_update(trajectory, setting: Setting, keep_graph=False, progress=None, events=None, stop=None):
        with attention():
            update(
                policy,
                reference,
                trajectory,
                advantages,
                setting,
                keep_graph=keep_graph,
                progress=progress if progress is not None else [],
                budget=stop,
                events=events,
            )
        opt.step()

    with count_syncs(device, out, "host_syncs_warmup_update_1_step"):
        do_update(warm_traj, warm)
    del warm_traj
    lap("warmup_update")
    if cuda:
        out["static_gb"] = torch.cuda.memory_allocated(device) / 1e9  # weights, masters, AdamW, trajectory
    events: list = []
    with clock(out, "update"):
        if cuda:
            events.append(torch.cuda.Event(enable_timing=True))
            events[0].record()
        do_update(traj, s, events=events if cuda else None)
    if cuda:
        out["update_step_ms"] = [round(a.elapsed_time(b), 1) for a, b in zip(events, events[1:])]
    out["iteration_s"] = out["rollout_s"] + out["update_s"]
    out["mfu_update"] = out["flops_update"] / out["update_s"] / rate
    out["hfu_update"] = out["flops_update_hardware"] / out["update_s"] / rate
    lap("update")
    save(out)

    if profile:
        # About one rollout step, one trained step and the profiler's overhead, twice for the warm call.
        need = 3 * (out["rollout_step_ms"] / 1e3 + out["update_s"] / S_train) + 5
        if budget.left() < need + 5:
            out["profile"] = f"skipped: {budget.left():.0f} s of budget left, about {need:.0f} s needed"
        else:
            try:

                def one_rollout_step():
                    with torch.no_grad(), attention():
                        predict(policy, traj.states[0], traj.timesteps[0], traj.context_latent, traj.actions)

                def one_trained_step():
                    with attention():
                        step_loss(
                            policy, reference, traj, 0, slice(0, s.micro_batch), advantages, s
                        ).backward()
                    opt.zero_grad()

                one_trained_step()  # warm (grad buffers after zero_grad)
                out["profile_rollout_step"] = profile_summary(one_rollout_step, device)
                out["profile_trained_step"] = profile_summary(one_trained_step, device)
            except OutOfBudget:
                raise
            except Exception as err:
                out["profile"] = f"failed: {type(err).__name__}: {err}"
            opt.zero_grad()
        lap("profile")
        save(out)

    if variants:
        table = variants_phase(
            policy,
            reference,
            traj,
            advantages,
            s,
            variants,
            variant_steps,
            attention,
            opt,
            clock,
            budget,
            out,
            save,
        )
        home()
        lap("variants")
        save(out)
        del table

    if compile_rollout_steps:
        rows = out["rollout_compiled"] = {"steps_timed": compile_rollout_steps}
        for key, compiled in (("eager", False), ("compiled", True)):
            need = (compile_rollout_steps + 1) * out["rollout_step_ms"] / 1e3 * 1.5 + 5
            need += COMPILE_ALLOWANCE_S[device.type] if compiled else 0.0
            if budget.left() < need:
                rows[key] = {
                    "status": f"skipped: {budget.left():.0f} s of budget left, about {need:.0f} s needed"
                }
                continue
            rows[key] = row = {}
            time_rollout_steps(policy, traj, compiled, compile_rollout_steps, attention, clock, budget, row)
            if row.get("ms_per_step_median"):
                row["mfu_sampling"] = N * F_fwd / (row["ms_per_step_median"] / 1e3) / rate
            save(out)
        home()
        lap("rollout_compiled")
        save(out)

    if naive:
        naive_out: dict = {"oom": False, "stopped_by_budget": False}
        progress: list[float] = []
        # The naive update runs out of memory about half way on 80 GB; give it the full update's time.
        if budget.left() < out["update_s"] + 10:
            naive_out["skipped"] = (
                f"{budget.left():.0f} s of budget left, update took {out['update_s']:.0f} s"
            )
        else:
            margin = Budget(None if budget.seconds is None else budget.seconds - 5)
            try:
                with clock(naive_out, "update"):
                    do_update(traj, s, keep_graph=True, progress=progress, stop=margin)
            except torch.OutOfMemoryError:
                naive_out["oom"] = True
            except OutOfBudget:
                naive_out["stopped_by_budget"] = True
            # After the except blocks, so the failed step's frames (and their graphs) are released.
            opt.zero_grad()
            if cuda:
                naive_out["peak_gb"] = torch.cuda.max_memory_allocated(device) / 1e9
                torch.cuda.empty_cache()
        naive_out["steps_done"] = len(progress)
        naive_out["allocated_gb_per_step"] = [round(x, 2) for x in progress]
        if cuda and len(progress) > 1:
            growth = (progress[-1] - progress[0]) / (len(progress) - 1)
            naive_out["graph_gb_per_step"] = round(growth, 2)
            naive_out["needed_gb_estimate"] = round(progress[0] + growth * (S_train - 1), 1)
        out["naive_keep_all_graphs"] = naive_out
        lap("naive")
        save(out)
    out["complete"] = True
    return out


def time_rollout_steps(policy, traj, compiled, steps, attention, clock, budget, res) -> dict:
    """One warm and ``steps`` timed rollout-step forwards (``predict`` of all ``G`` rollouts under
    ``no_grad`` on the trajectory's states) with eager or ``torch.compile``d blocks, into ``res``:
    ``compile_s`` (the warm call), ``ms_per_step``, ``ms_per_step_median``, ``status``."""
    device = traj.states.device
    cuda = device.type == "cuda"
    try:
        with guarded(res, budget, "the compiled rollout") as where:
            configure_blocks(policy, dataclasses.replace(PAPER, checkpoint_blocks=0, compile_blocks=compiled))
            clock.sync()
            start = time.perf_counter()

            def forward(k):
                with torch.no_grad(), attention():
                    predict(policy, traj.states[k], traj.timesteps[k], traj.context_latent, traj.actions)

            forward(0)
            clock.sync()
            res["compile_s"] = time.perf_counter() - start
            ms = []
            for i in range(steps):
                where["at"] = f"timed step {i + 1}"
                k = (1 + i) % (traj.states.shape[0] - 1)
                if cuda:
                    a, b = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
                    a.record()
                    forward(k)
                    b.record()
                    b.synchronize()
                    ms.append(a.elapsed_time(b))
                else:
                    t0 = time.perf_counter()
                    forward(k)
                    ms.append((time.perf_counter() - t0) * 1e3)
            res["ms_per_step"] = [round(x, 1) for x in ms]
            res["ms_per_step_median"] = statistics.median(ms)
    finally:
        restore_blocks(policy)
        if cuda:
            torch.cuda.empty_cache()
    return res


def variants_phase(
    policy,
    reference,
    traj,
    advantages,
    s,
    variants,
    steps,
    attention,
    opt,
    clock,
    budget,
    out,
    save,
) -> dict:
    """The update variants table (``out["update_variants"]``): the baseline ``s`` first, then each variant.

    Per variant: ``time_variant``, then the projected update ``S_train x median step + optimizer step``
    (the optimizer step timed here once) and its MFU against the run's matmul rate. A variant whose
    estimated time (``steps + 1`` baseline steps x 1.5, plus ``COMPILE_ALLOWANCE_S`` for a new compiled
    micro-batch) does not fit the budget left is skipped.
    """
    device = advantages.device
    num_layers = len(policy.blocks)
    S_train = num_trained_steps(s.num_steps, s.timestep_fraction)
    table: dict = {
        "steps_timed": steps,
        "note": "projected update = trained steps x median ms/step + optimizer step (not a measured update)",
        "rows": [],
    }
    out["update_variants"] = table
    opt.zero_grad()
    times = []
    for _ in range(2):  # the first may still allocate; AdamW's states exist since the warm-up
        clock.sync()
        start = time.perf_counter()
        opt.step()
        clock.sync()
        times.append(time.perf_counter() - start)
    table["optimizer_step_s"] = opt_s = min(times)
    step_s = out["update_s"] / S_train  # the baseline's seconds per trained step: the estimate
    rate = out["matmul_tflops"] * 1e12
    compiled: set[int] = set()
    todo = [(variant_name(s, num_layers) + " (baseline)", s), *variants]
    for name, v in todo:
        row: dict = {
            "variant": name,
            "setting": {
                "micro_batch": v.micro_batch,
                "checkpoint_blocks": num_layers if v.checkpoint_blocks is None else v.checkpoint_blocks,
                "compile_blocks": v.compile_blocks,
            },
        }
        table["rows"].append(row)
        new_compile = v.compile_blocks and v.micro_batch not in compiled
        need = (steps + 1) * step_s * 1.5 + (COMPILE_ALLOWANCE_S[device.type] if new_compile else 0.0) + 5
        if budget.left() < need:
            row["status"] = f"skipped: {budget.left():.0f} s of budget left, about {need:.0f} s needed"
            continue
        row["status"] = "running"
        save(out)
        time_variant(
            policy,
            reference,
            traj,
            advantages,
            v,
            steps=steps,
            attention=attention,
            opt=opt,
            clock=clock,
            budget=budget,
            res=row,
        )
        if v.compile_blocks and "compile_s" in row:
            compiled.add(v.micro_batch)
        if row.get("ms_per_step_median") is not None:
            row["projected_update_s"] = S_train * row["ms_per_step_median"] / 1e3 + opt_s
            row["projected_mfu_update"] = out["flops_update"] / row["projected_update_s"] / rate
        save(out)
    return table


def _pct(x) -> str:
    return f"{x:.1%}" if isinstance(x, float) else "n/a"


def _num(x, fmt: str) -> str:
    return format(x, fmt) if isinstance(x, (int, float)) else "n/a"


def markdown(r: dict) -> str:
    """The result as markdown: what ran, the phase table, memory, attention, naive update, profiles."""
    s = r.get("setting", {})
    lines = [
        f"device: {r.get('device')}; torch {r.get('torch')}, CUDA {r.get('cuda')}, cuDNN {r.get('cudnn')}, "
        f"diffusers {r.get('diffusers')}; parameters {r.get('param_dtype')}",
        f"measured matmul rate: {r.get('matmul_tflops', float('nan')):.4g} TFLOP/s "
        "(8192^3; bf16 on CUDA, fp32 on the CPU), "
        f"{r.get('matmul_model_shape_tflops', float('nan')):.4g} at the MLP's shape; "
        f"{r.get('parameters', 0) / 1e6:.1f} M trained parameters; setting {json.dumps(s)}",
        f"main setting: {r.get('setting_spec')} (mbN micro-batch of the update, ckK the first K blocks "
        "activation-checkpointed, compile = torch.compile of each block)",
    ]
    if not r.get("complete"):
        lines.append(f"\n**PARTIAL RESULT**: {r.get('stopped', 'the run did not finish')}")
    lines += ["", "| phase | time | model FLOPs | MFU | peak GPU memory |", "|---|---|---|---|---|"]
    if "rollout_s" in r:
        lines.append(
            f"| rollout ({s['num_steps']} steps x G = {s['group_size']}, + VAE) | {r['rollout_s']:.1f} s "
            f"(VAE {r['rollout_vae_s']:.1f} s) | {r['flops_rollout'] / 1e15:.2f} PFLOP | "
            f"{_pct(r['mfu_rollout'])} without the VAE, {_pct(r['mfu_rollout_incl_vae'])} with | "
            f"{r.get('rollout_peak_gb', float('nan')):.1f} GB |"
        )
    if "update_s" in r:
        lines.append(
            f"| update ({r['trained_steps']} trained steps + AdamW) | {r['update_s']:.1f} s | "
            f"{r['flops_update'] / 1e15:.2f} PFLOP | {_pct(r['mfu_update'])} "
            f"({_pct(r['hfu_update'])} counting the recompute) | "
            f"{r.get('update_peak_gb', float('nan')):.1f} GB |"
        )
        lines.append(f"| one GRPO iteration | {r['iteration_s']:.1f} s | | | |")
    if "static_gb" in r:
        lines.append(
            f"\nallocated between phases (weights, masters, AdamW, trajectory): {r['static_gb']:.1f} GB"
        )
    if "update_step_ms" in r:
        lines.append(f"\nupdate, ms per trained step: {r['update_step_ms']}")
    if "attention" in r:
        lines += ["", f"attention kernel chosen: {r['attention'].get('chosen')}", ""]
        lines += [
            "| SDPA backend | fwd ms | fwd+bwd ms | fwd TFLOP/s | fwd+bwd TFLOP/s | rel. err. |",
            "|---|---|---|---|---|---|",
        ]
        for name, p in r["attention"]["probe"].items():
            if "error" in p:
                lines.append(f"| {name} | {p['error']} | | | | |")
            else:
                lines.append(
                    f"| {name} | {p['fwd_ms']} | {p['fwd_bwd_ms']} | {p['fwd_tflops']} | "
                    f"{p['fwd_bwd_tflops']} | {p['rel_err_vs_flash']} |"
                )
    if "update_variants" in r:
        t = r["update_variants"]
        lines += [
            "",
            f"update variants, same trajectory ({t['steps_timed']} timed trained steps each after one warm "
            f"step; {t['note']}; optimizer step {t.get('optimizer_step_s', float('nan')):.2f} s):",
            "",
            "| variant | compile s | ms/step (median) | projected update s | projected MFU | peak GB "
            "| status |",
            "|---|---:|---:|---:|---:|---:|---|",
        ]
        for row in t["rows"]:
            lines.append(
                f"| {row['variant']} | {_num(row.get('compile_s'), '.1f')} | "
                f"{_num(row.get('ms_per_step_median'), '.1f')} | "
                f"{_num(row.get('projected_update_s'), '.1f')} | "
                f"{_pct(row.get('projected_mfu_update'))} | {_num(row.get('peak_gb'), '.1f')} | "
                f"{row.get('status')} |"
            )
    if "rollout_compiled" in r:
        c = r["rollout_compiled"]
        lines += [
            "",
            f"rollout step (transformer forward of the G rollouts), eager vs compiled blocks, "
            f"{c['steps_timed']} timed steps after one warm one:",
            "",
            "| blocks | compile s | ms/step (median) | sampling MFU | status |",
            "|---|---:|---:|---:|---|",
        ]
        for key in ("eager", "compiled"):
            row = c.get(key, {})
            lines.append(
                f"| {key} | {_num(row.get('compile_s'), '.1f')} | "
                f"{_num(row.get('ms_per_step_median'), '.1f')} | {_pct(row.get('mfu_sampling'))} | "
                f"{row.get('status')} |"
            )
    if "naive_keep_all_graphs" in r:
        lines.append(f"\nnaive keep-all-graphs update: {json.dumps(r['naive_keep_all_graphs'])}")
    for key in ("host_syncs_warmup_rollout_2_steps", "host_syncs_warmup_update_1_step"):
        if key in r:
            lines.append(f"\n{key}: {json.dumps(r[key])}")
    for key in ("profile_rollout_step", "profile_trained_step"):
        p = r.get(key)
        if not isinstance(p, dict):
            continue
        lines += [
            f"\n{key}: {p['kernel_ms']} ms of kernels in {p['wall_ms_profiled']} ms profiled; "
            f"groups {json.dumps(p['groups'])}",
            "",
            "| kernel | calls | ms | share |",
            "|---|---|---|---|",
            *[f"| `{t['name'][:90]}` | {t['calls']} | {t['ms']} | {t['share']:.1%} |" for t in p["top"]],
        ]
    if "profile" in r:
        lines.append(f"\nprofile: {r['profile']}")
    if "phase_wall_s" in r:
        lines.append(
            f"\nwall seconds per phase: {json.dumps(r['phase_wall_s'])}; total {r.get('elapsed_s')} s"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tiny", action="store_true", help="the tiny config on the CPU (a smoke run)")
    parser.add_argument("--no-naive", action="store_true", help="skip the keep-all-graphs comparison")
    parser.add_argument("--no-profile", action="store_true", help="skip the kernel profile")
    parser.add_argument("--out", type=Path, default=None, help="folder for grpo_step.json and grpo_step.md")
    parser.add_argument(
        "--budget-s",
        type=float,
        default=None,
        help="seconds for the whole process (from its start); phases that would not fit are skipped and "
        "the timer stops the run at the budget, printing the partial results (exit status 0)",
    )
    parser.add_argument(
        "--setting",
        default=None,
        metavar="SPEC",
        help="the main run's rollout and update setting, one SPEC as in --update-variants (e.g. "
        "mb2:ck0:compile); default: the model's own checkpointing of every block, micro-batch G",
    )
    parser.add_argument(
        "--update-variants",
        default=None,
        metavar="SPEC[,SPEC...]",
        help="update settings timed against the baseline on the same trajectory, after the profile and "
        "before the keep-all-graph update; SPEC joins by ':' mbN (micro-batch), ckK (the first K blocks "
        "checkpointed, the rest keep their activations), compile (torch.compile each block), e.g. "
        "mb2:ck0,mb4:ck14,mb8:ck28:compile",
    )
    parser.add_argument(
        "--variant-steps", type=int, default=4, help="timed trained steps per update variant (default 4)"
    )
    parser.add_argument(
        "--compile-rollout-steps",
        type=int,
        default=0,
        help="after the update variants, time this many rollout-step forwards with eager and with compiled "
        "blocks (default 0: not measured)",
    )
    args = parser.parse_args(argv)
    if args.budget_s is not None and not args.budget_s > 0:
        parser.error(f"--budget-s must be > 0, got {args.budget_s}")
    if args.compile_rollout_steps < 0:
        parser.error(f"--compile-rollout-steps must be >= 0, got {args.compile_rollout_steps}")
    if args.variant_steps < 1:
        parser.error(f"--variant-steps must be >= 1, got {args.variant_steps}")
    setting = TINY if args.tiny else PAPER
    if args.setting is not None:
        try:
            (_, setting), *more = parse_variants(args.setting, setting)
        except ValueError as err:
            parser.error(f"--setting: {err}")
        if more:
            parser.error(f"--setting takes one SPEC, got {args.setting!r}")
    variants: list = []
    if args.update_variants is not None:
        try:
            variants = parse_variants(args.update_variants, setting)
        except ValueError as err:
            parser.error(f"--update-variants: {err}")
    if args.tiny:
        device = torch.device("cpu")
    else:
        if not torch.cuda.is_available():
            raise SystemExit("the paper-scale benchmark needs a CUDA device; use --tiny on the CPU")
        device = torch.device("cuda")

    def save(result: dict) -> None:
        result["elapsed_s"] = round(time.monotonic() - START, 1)
        print(
            json.dumps({k: v for k, v in result.items() if not k.startswith("profile_")}, default=str),
            flush=True,
        )
        if args.out is not None:
            args.out.mkdir(parents=True, exist_ok=True)
            (args.out / "grpo_step.json").write_text(json.dumps(result, indent=2, default=str))
            (args.out / "grpo_step.md").write_text(markdown(result))

    budget = Budget(args.budget_s)
    out: dict = {"budget_s": args.budget_s, "complete": False, "torch": torch.__version__}
    try:
        budget.arm()
        if budget.left() <= 0:
            raise OutOfBudget("the budget was spent before the first phase")
        run(
            setting,
            device,
            out,
            naive=not args.no_naive,
            profile=not args.no_profile,
            save=save,
            budget=budget,
            variants=variants,
            variant_steps=args.variant_steps,
            compile_rollout_steps=args.compile_rollout_steps,
        )
    except OutOfBudget as err:
        out["stopped"] = f"out of budget ({args.budget_s} s): {err}"
    except BaseException as err:
        out["stopped"] = f"error: {type(err).__name__}: {err}"
        out["traceback"] = traceback.format_exc()
        save(out)
        raise
    finally:
        budget.disarm()
    save(out)
    print(markdown(out), flush=True)
    return out


if __name__ == "__main__":
    main()
