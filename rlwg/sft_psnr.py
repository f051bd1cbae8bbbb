"""``python -m rlwg.sft_psnr --weights sft_default``: PSNR of ODE rollouts per regime vs copy-x_0.

For each ``--num-steps`` and ``--cfg-scale``, :func:`rlwg.training.sft.evaluate_regimes` rolls the world
model out from the start frames of ``--num`` synthetic sequences per regime (seen, counterfactual,
unseen) and scores the rollouts against the true render, beside the copy-x_0 baseline and the mirror
control; the table is printed, and written as Markdown with ``--markdown``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from rlwg.models import load_world_model
from rlwg.text_tables import markdown_table, print_table
from rlwg.training.sft import ValidationOptions, evaluate_regimes


def main(args: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m rlwg.sft_psnr", description=__doc__.splitlines()[0])
    p.add_argument("--weights", default="sft_default", help="shipped name, .safetensors or SFT .ckpt")
    p.add_argument("--num", type=int, default=16)
    p.add_argument("--split", default="eval", choices=("train", "val", "eval"))
    p.add_argument("--num-steps", type=int, nargs="+", default=[ValidationOptions.num_steps])
    p.add_argument("--shift", type=float, default=ValidationOptions.shift)
    p.add_argument("--cfg-scale", type=float, nargs="+", default=[0.0])
    p.add_argument("--cache-dir", default="runs/cache")
    p.add_argument("--device", default="cpu", help="where the rollouts run, e.g. cuda")
    p.add_argument("--markdown", default=None, help="also write the table as Markdown to this file")
    a = p.parse_args(args)
    model = load_world_model(a.weights)
    header = ["steps", "cfg", "regime", "PSNR rollout (dB)", "PSNR copy-x_0 (dB)", "gain (dB)"]
    table = []
    for steps in a.num_steps:
        for cfg in a.cfg_scale:
            print(f"[rlwg] {a.num} sequences per regime, {steps} ODE steps, cfg {cfg:g} ...", flush=True)
            rows = evaluate_regimes(
                model,
                num=a.num,
                split=a.split,
                cache_dir=a.cache_dir,
                device=a.device,
                sampling=ValidationOptions(num_steps=steps, shift=a.shift, cfg_scale=cfg),
            )
            for row in rows:
                if "value" in row:
                    table.append(
                        [str(steps), f"{cfg:g}", row["regime"], f"{row['value'].mean():.4f}", "", ""]
                    )
                    continue
                gain = row["psnr"] - row["psnr_copy_x0"]
                table.append([
                    str(steps), f"{cfg:g}", row["regime"], f"{row['psnr'].mean():.2f}",
                    f"{row['psnr_copy_x0'].mean():.2f}", f"{gain.mean():+.2f} ± {gain.std():.2f}",
                ])  # fmt: skip
    align = ["right", "right", "left", "right", "right", "right"]
    print_table(header, table, title=f"{a.weights}: {a.num} {a.split} sequences per regime", align=align)
    if a.markdown:
        Path(a.markdown).write_text(markdown_table(header, table, align), encoding="utf-8")
        print(f"[rlwg] wrote {a.markdown}")


if __name__ == "__main__":
    main()
