"""One GRPO iteration of the Cosmos-Predict2-2B world model at the paper's scale, on one GPU (issue 10).

The 2B architecture with random weights, 480 x 640, 13 frames (4 latent frames), ``G = 8`` rollouts
of one context, 35 SDE steps, the first 21 trained (paper Table 5), bf16 autocast with fp32 master
weights and fused AdamW, SDPA attention (flash on CUDA), activation checkpointing of every block,
a frozen bf16 reference copy for the KL, the Wan2.1 VAE for context encoding and rollout decoding,
and a stand-in evaluator of negligible cost. Measured:

- seconds of the rollout phase (sampling + VAE) and of the update phase (21 trained steps, their
  backward, the optimizer step), and peak GPU memory of each;
- the model FLOP utilisation of each: transformer FLOPs (``rlwg.models.cosmos.transformer_flops``,
  forward ``F``, backward ``2F``, checkpoint recompute not counted) over the phase's time, against
  the bf16 matrix-product rate measured in the same run;
- the straightforward update that keeps the graph of all trained steps and backpropagates once
  (the paper's description): its peak memory, or the step at which it runs out of memory;
- a profile of one rollout step and one trained step (top kernels by GPU time).

The update here backpropagates every trained step as soon as its loss exists (what
``GRPOModule._update`` does): the summed loss of eq. 10 is a sum over steps, so the gradient is the
same as the keep-all-graph version while only one step's graph is alive.

    python benchmarks/grpo_step.py --out results/            # the paper's scale, CUDA
    python benchmarks/grpo_step.py --tiny --out /tmp/tiny    # tiny config on the CPU (a smoke run)
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import dataclasses
import json
import platform
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from rlwg.diffusion import predict, rollout, sde_transition, transition_log_prob
from rlwg.diffusion.rollout import NUM_CONTEXT_FRAMES
from rlwg.models.cosmos import COSMOS_PRESETS, CosmosActionWorldModel, WanAutoencoder, transformer_flops
from rlwg.rewards.advantage import group_advantages
from rlwg.training.grpo_loss import clipped_surrogate, gaussian_mean_kl, likelihood_ratio, num_trained_steps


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


PAPER = Setting(preset="cosmos_predict2_2b", vae="wan2.1", H=480, W=640)
TINY = Setting(preset="cosmos_tiny", vae="wan_tiny", H=64, W=64, group_size=4, num_steps=6, micro_batch=4)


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
    """The VAE with its encode/decode time recorded, so the rollout phase can be split."""

    def __init__(self, ae: WanAutoencoder, clock: Clock):
        self.ae, self.clock, self.seconds = ae, clock, 0.0

    def latent_shape(self, T, H, W):
        return self.ae.latent_shape(T, H, W)

    def _timed(self, fn, x):
        self.clock.sync()
        start = time.perf_counter()
        out = fn(x)
        self.clock.sync()
        self.seconds += time.perf_counter() - start
        return out

    def encode(self, video):
        return self._timed(self.ae.encode, video)

    def decode(self, latent):
        return self._timed(self.ae.decode, latent)


def matmul_rate(device: torch.device, dtype: torch.dtype, n: int, reps: int) -> float:
    """Measured dense matrix-product FLOP/s of an ``n x n x n`` product."""
    a = torch.randn(n, n, device=device, dtype=dtype)
    b = torch.randn(n, n, device=device, dtype=dtype)
    clock = Clock(device)
    for _ in range(3):
        a @ b
    clock.sync()
    start = time.perf_counter()
    for _ in range(reps):
        a @ b
    clock.sync()
    return 2 * n**3 * reps / (time.perf_counter() - start)


def stand_in_rewards(video: torch.Tensor) -> dict[str, torch.Tensor]:
    """A reward of negligible cost with spread within the group (the mean brightness of the rollout)."""
    return {"brightness": video.float().mean(dim=(1, 2, 3, 4))}  # (N,)


def step_loss(policy, reference, traj, k: int, rows: torch.Tensor, advantages, s: Setting) -> torch.Tensor:
    """Eq. 10 plus ``beta`` KL of step ``k`` for rollouts ``rows``, scaled by ``1 / (N S_train)``."""
    x_t, x_next = traj.states[k, rows], traj.states[k + 1, rows]  # 2 x (n, C, T', h, w)
    t, t_next = traj.timesteps[k], traj.timesteps[k + 1]
    ctx, actions = traj.context_latent[rows], traj.actions[rows]
    v = predict(policy, x_t, t, ctx, actions).float()  # (n, C, T', h, w)
    mean, std = sde_transition(v, x_t, t, t_next, eta=s.eta)  # (n, C, T', h, w), (n,)
    log_prob = transition_log_prob(x_next, mean, std, num_context_frames=NUM_CONTEXT_FRAMES)  # (n,)
    ratio = likelihood_ratio(log_prob, traj.log_probs[k, rows])  # (n,)
    loss = clipped_surrogate(ratio, advantages[rows], clip_range=s.clip_range)  # (n,) eq. 10
    with torch.no_grad():
        v_ref = predict(reference, x_t, t, ctx, actions).float()  # (n, C, T', h, w)
        ref_mean, _ = sde_transition(v_ref, x_t, t, t_next, eta=s.eta)
    n = NUM_CONTEXT_FRAMES
    loss = loss + s.kl_beta * gaussian_mean_kl(mean[:, :, n:], ref_mean[:, :, n:], std)  # (n,)
    N, S_train = traj.log_probs.shape[1], num_trained_steps(s.num_steps, s.timestep_fraction)
    return loss.sum() / (N * S_train)


def update(policy, reference, traj, advantages, s: Setting, *, keep_graph: bool, progress: list) -> None:
    """Gradients of the trained steps; ``keep_graph`` holds every step's graph for one backward.

    ``progress`` gets the allocated GPU memory (GB) after each trained step's forward (and backward),
    so a run that runs out of memory still says how far it got and how fast its memory grew.
    """
    N = traj.log_probs.shape[1]
    cuda = advantages.device.type == "cuda"
    total = None
    for k in range(num_trained_steps(s.num_steps, s.timestep_fraction)):
        for lo in range(0, N, s.micro_batch):
            rows = torch.arange(lo, min(N, lo + s.micro_batch), device=advantages.device)  # (n,)
            loss = step_loss(policy, reference, traj, k, rows, advantages, s)
            if keep_graph:
                total = loss if total is None else total + loss
            else:
                loss.backward()
        progress.append(torch.cuda.memory_allocated(advantages.device) / 1e9 if cuda else 0.0)
    if keep_graph:
        total.backward()


def profile_table(fn, device: torch.device, rows: int = 12) -> str:
    activities = [torch.profiler.ProfilerActivity.CPU]
    sort = "cpu_time_total"
    if device.type == "cuda":
        activities.append(torch.profiler.ProfilerActivity.CUDA)
        sort = "cuda_time_total"
    with torch.profiler.profile(activities=activities) as prof:
        fn()
        Clock(device).sync()
    return prof.key_averages().table(sort_by=sort, row_limit=rows, max_name_column_width=60)


def run(s: Setting, device: torch.device, *, naive: bool, profile: bool, save, seed: int = 0) -> dict:
    """The measurements; ``save(out)`` runs after each phase, so a later failure keeps the earlier ones."""
    cuda = device.type == "cuda"
    torch.manual_seed(seed)
    clock = Clock(device)
    out: dict = {
        "setting": s.__dict__,
        "device": torch.cuda.get_device_name(device) if cuda else f"CPU ({platform.machine()})",
    }
    amp = torch.autocast("cuda", dtype=torch.bfloat16) if cuda else contextlib.nullcontext()
    attention = contextlib.nullcontext()
    if cuda:
        from torch.nn.attention import SDPBackend, sdpa_kernel

        # Fused kernels only: the math fallback would materialise the 4800 x 4800 score matrices.
        attention = sdpa_kernel(
            [SDPBackend.FLASH_ATTENTION, SDPBackend.CUDNN_ATTENTION, SDPBackend.EFFICIENT_ATTENTION]
        )

    with torch.device(device):  # initialise the 2B weights on the GPU, not on the host's cores
        policy = CosmosActionWorldModel(s.preset, gradient_checkpointing=True)
    reference = copy.deepcopy(policy).requires_grad_(False).eval()
    if cuda:
        reference.to(torch.bfloat16)
    with torch.device(device):
        ae = WanAutoencoder(s.vae, torch_dtype="bfloat16" if cuda else None)
    ae.vae.enable_slicing()  # decode the G rollouts one at a time: the 480p decoder's activations are large
    timed_ae = TimedAutoencoder(ae, clock)
    params = [p for m in policy.trainable_modules() for p in m.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(
        params, lr=1e-5, betas=(0.9, 0.99), weight_decay=0.1, **({"fused": True} if cuda else {})
    )
    out["parameters"] = sum(p.numel() for p in params)

    C, Tl, h, w = policy.latent_shape(s.T, s.H, s.W)
    F_fwd = transformer_flops(COSMOS_PRESETS[s.preset], Tl, h, w)  # one latent video
    S_train = num_trained_steps(s.num_steps, s.timestep_fraction)
    N = s.group_size
    out["matmul_tflops"] = (
        matmul_rate(
            device, torch.bfloat16 if cuda else torch.float32, 8192 if cuda else 1024, 50 if cuda else 5
        )
        / 1e12
    )
    out["trained_steps"] = S_train
    out["flops_rollout"] = s.num_steps * N * F_fwd
    out["flops_update"] = S_train * N * (3 + 1) * F_fwd  # policy forward + backward, reference forward

    g = torch.Generator().manual_seed(seed)
    context = torch.rand(1, 3, s.H, s.W, generator=g).to(device)
    actions = (torch.randn(1, s.T - 1, 6, generator=g) * 0.1).cumsum(1).to(device)

    def do_rollout(setting: Setting):
        with amp, attention:
            return rollout(
                policy, timed_ae, context, actions, N, num_steps=setting.num_steps, eta=s.eta, seed=seed
            )

    # Warm-ups (kernels, allocator, cuDNN plans, AdamW states) on a 2-step schedule: same shapes, less time.
    warm = dataclasses.replace(s, num_steps=2)
    warm_traj = do_rollout(warm)
    timed_ae.seconds = 0.0
    with clock(out, "rollout"):
        traj = do_rollout(s)
    out["rollout_vae_s"] = timed_ae.seconds
    advantages, _ = group_advantages(stand_in_rewards(traj.video), N)  # (N,) eq. 9

    def do_update(trajectory, setting: Setting, keep_graph=False, progress=None):
        with amp, attention:
            update(
                policy,
                reference,
                trajectory,
                advantages.to(device),
                setting,
                keep_graph=keep_graph,
                progress=progress if progress is not None else [],
            )
        opt.step()
        opt.zero_grad(set_to_none=True)

    do_update(warm_traj, warm)
    del warm_traj
    with clock(out, "update"):
        do_update(traj, s)
    out["iteration_s"] = out["rollout_s"] + out["update_s"]
    rate = out["matmul_tflops"] * 1e12
    out["mfu_rollout"] = out["flops_rollout"] / (out["rollout_s"] - out["rollout_vae_s"]) / rate
    out["mfu_rollout_incl_vae"] = out["flops_rollout"] / out["rollout_s"] / rate
    out["mfu_update"] = out["flops_update"] / out["update_s"] / rate
    save(out)

    if naive:
        naive_out: dict = {"oom": False}
        progress: list[float] = []
        try:
            with clock(naive_out, "update"):
                do_update(traj, s, keep_graph=True, progress=progress)
        except torch.OutOfMemoryError:
            naive_out["oom"] = True
        # After the except block, so the failed step's frames (and their graphs) are released.
        naive_out["steps_done"] = len(progress)
        naive_out["allocated_gb_per_step"] = [round(x, 2) for x in progress]
        if cuda:
            naive_out["peak_gb"] = torch.cuda.max_memory_allocated(device) / 1e9
            if len(progress) > 1:
                growth = (progress[-1] - progress[0]) / (len(progress) - 1)
                naive_out["graph_gb_per_step"] = round(growth, 2)
                naive_out["needed_gb_estimate"] = round(progress[0] + growth * (S_train - 1), 1)
        opt.zero_grad(set_to_none=True)
        if cuda:
            torch.cuda.empty_cache()
        out["naive_keep_all_graphs"] = naive_out
        save(out)

    if profile:

        def one_rollout_step():
            with torch.no_grad(), amp, attention:
                predict(policy, traj.states[0], traj.timesteps[0], traj.context_latent, traj.actions)

        def one_trained_step():
            with amp, attention:
                rows = torch.arange(N, device=device)
                step_loss(policy, reference, traj, 0, rows, advantages.to(device), s).backward()
            opt.zero_grad(set_to_none=True)

        out["profile_rollout_step"] = profile_table(one_rollout_step, device)
        out["profile_trained_step"] = profile_table(one_trained_step, device)
        save(out)
    return out


def markdown(r: dict) -> str:
    s = r["setting"]
    rows = [
        (
            f"rollout phase ({s['num_steps']} steps x G = {s['group_size']}, + VAE)",
            f"{r['rollout_s']:.1f} s",
            f"{r['mfu_rollout']:.1%} without its {r['rollout_vae_s']:.1f} s of VAE, "
            f"{r['mfu_rollout_incl_vae']:.1%} with",
        ),
        (
            f"update phase ({r['trained_steps']} trained steps + AdamW)",
            f"{r['update_s']:.1f} s",
            f"{r['mfu_update']:.1%}",
        ),
        ("one GRPO iteration", f"{r['iteration_s']:.1f} s", ""),
    ]
    lines = [
        f"device: {r['device']}; measured matmul rate {r['matmul_tflops']:.3g} TFLOP/s; "
        f"{r['parameters'] / 1e6:.1f} M trained parameters; setting {json.dumps(s)}",
        "",
        "| phase | time | MFU |",
        "|---|---|---|",
        *[f"| {a} | {b} | {c} |" for a, b, c in rows],
    ]
    for key in ("rollout", "update"):
        if f"{key}_peak_gb" in r:
            lines.append(f"\npeak GPU memory, {key}: {r[f'{key}_peak_gb']:.1f} GB")
    if "naive_keep_all_graphs" in r:
        lines.append(f"\nnaive keep-all-graphs update: {json.dumps(r['naive_keep_all_graphs'])}")
    for key in ("profile_rollout_step", "profile_trained_step"):
        if key in r:
            lines += [f"\n{key}:\n", "```", r[key], "```"]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tiny", action="store_true", help="the tiny config on the CPU (a smoke run)")
    parser.add_argument("--no-naive", action="store_true", help="skip the keep-all-graphs comparison")
    parser.add_argument("--no-profile", action="store_true", help="skip the kernel profile")
    parser.add_argument("--out", type=Path, default=None, help="folder for grpo_step.json and grpo_step.md")
    args = parser.parse_args(argv)
    if args.tiny:
        setting, device = TINY, torch.device("cpu")
    else:
        if not torch.cuda.is_available():
            raise SystemExit("the paper-scale benchmark needs a CUDA device; use --tiny on the CPU")
        setting, device = PAPER, torch.device("cuda")

    def save(result: dict) -> None:
        print(
            json.dumps({k: v for k, v in result.items() if not k.startswith("profile")}, default=str),
            flush=True,
        )
        if args.out is not None:
            args.out.mkdir(parents=True, exist_ok=True)
            (args.out / "grpo_step.json").write_text(json.dumps(result, indent=2, default=str))
            (args.out / "grpo_step.md").write_text(markdown(result))

    result = run(setting, device, naive=not args.no_naive, profile=not args.no_profile, save=save)
    print(markdown(result))
    return result


if __name__ == "__main__":
    main()
