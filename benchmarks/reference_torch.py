"""The reference of BENCHMARKS.md, timed on this machine: Diffusion Policy's transformer denoiser.

  /path/to/torch-venv/bin/python benchmarks/reference_torch.py --memory 3 396 --json out.json

A PyTorch model of the same shape as Diffusion Policy's `TransformerForDiffusion` (obs as
condition, time as the first condition token, causal attention, n_cond_layers=0): input
embedding + learned positions for the action tokens; the condition tokens (time + observations)
through a linear embedding, learned positions and the Linear-Mish-Linear condition MLP; a
pre-LN `nn.TransformerDecoder` (GELU, FFN 4x, dropout 0.1); LayerNorm and a linear head.
Trained with AdamW at the paper's shape (3 layers, 768 wide, 4 heads, 16 action tokens);
sampling recomputes the condition for every denoising step, as the reference does.

Needs only torch and numpy (run it with a Python that has torch; `controlvla bench
--reference-python` does). Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time

import torch
from torch import nn


class SinusoidalTime(nn.Module):
  def __init__(self, dim: int):
    super().__init__()
    self.dim = dim

  def forward(self, t: torch.Tensor) -> torch.Tensor:
    half = self.dim // 2
    freqs = torch.exp(-math.log(10000) * torch.arange(half, device=t.device) / (half - 1))
    angles = t[:, None].float() * freqs[None]
    return torch.cat([angles.sin(), angles.cos()], dim=-1)


class ReferenceDenoiser(nn.Module):
  """x [B, T, E], t [B], cond [B, T_obs, D] -> eps [B, T, E]."""

  def __init__(self, action_dim=10, horizon=16, obs_tokens=2, width=768, layers=3, heads=4):
    super().__init__()
    self.input_emb = nn.Linear(action_dim, width)
    self.pos_emb = nn.Parameter(torch.zeros(1, horizon, width))
    self.time_emb = SinusoidalTime(width)
    self.cond_obs_emb = nn.Linear(width, width)
    self.cond_pos_emb = nn.Parameter(torch.zeros(1, obs_tokens + 1, width))
    self.cond_mlp = nn.Sequential(
      nn.Linear(width, 4 * width), nn.Mish(), nn.Linear(4 * width, width)
    )
    layer = nn.TransformerDecoderLayer(
      width, heads, 4 * width, dropout=0.1, activation="gelu", batch_first=True, norm_first=True
    )
    self.decoder = nn.TransformerDecoder(layer, layers)
    self.drop = nn.Dropout(0.1)
    self.ln_f = nn.LayerNorm(width)
    self.head = nn.Linear(width, action_dim)
    self.register_buffer("mask", nn.Transformer.generate_square_subsequent_mask(horizon))
    t, s = torch.meshgrid(torch.arange(horizon), torch.arange(obs_tokens + 1), indexing="ij")
    self.register_buffer("memory_mask", torch.zeros(t.shape).masked_fill(t < s - 1, float("-inf")))

  def forward(self, x, t, cond):
    c = torch.cat([self.time_emb(t)[:, None], self.cond_obs_emb(cond)], dim=1)
    memory = self.cond_mlp(self.drop(c + self.cond_pos_emb))
    h = self.drop(self.input_emb(x) + self.pos_emb)
    h = self.decoder(h, memory, tgt_mask=self.mask, memory_mask=self.memory_mask)
    return self.head(self.ln_f(h))


def median_ms(fn, repeats: int, warmup: int = 2) -> float:
  for _ in range(warmup):
    fn()
  times = []
  for _ in range(repeats):
    start = time.perf_counter()
    fn()
    times.append((time.perf_counter() - start) * 1e3)
  return statistics.median(times)


def matmul_gflops(n: int = 2048) -> float:
  a, b = torch.randn(n, n), torch.randn(n, n)
  return 2 * n**3 / (median_ms(lambda: a @ b, 20, 3) * 1e-3) / 1e9


def train_ms(model, batch: int, obs_tokens: int, repeats: int) -> float:
  opt = torch.optim.AdamW(model.parameters(), lr=1e-4, betas=(0.95, 0.999), weight_decay=1e-6)
  x, cond = torch.randn(batch, 16, 10), torch.randn(batch, obs_tokens, 768)
  model.train()

  def step():
    t = torch.randint(0, 50, (batch,))
    loss = nn.functional.mse_loss(model(x, t, cond), x)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()

  return median_ms(step, repeats)


@torch.no_grad()
def denoise_step_ms(model, obs_tokens: int, repeats: int) -> float:
  model.eval()
  x, cond, t = torch.randn(1, 16, 10), torch.randn(1, obs_tokens, 768), torch.tensor([20])
  return median_ms(lambda: model(x, t, cond), repeats, warmup=5)


def main() -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument(
    "--memory",
    type=int,
    nargs="+",
    default=[3, 396],
    help="condition tokens including time (3: 2 obs + time; 396: ControlVLA's)",
  )
  parser.add_argument("--batch", type=int, default=64)
  parser.add_argument("--repeats", type=int, default=5)
  parser.add_argument("--json", help="also write the result here")
  args = parser.parse_args()
  torch.manual_seed(0)
  out = {
    "torch": torch.__version__,
    "threads": torch.get_num_threads(),
    "matmul_gflops_before": matmul_gflops(),
    "memory": {},
  }
  for m in args.memory:
    model = ReferenceDenoiser(obs_tokens=m - 1)
    big = m > 100  # a 396-token step takes seconds: fewer repeats
    out["memory"][str(m)] = {
      "train_ms": train_ms(
        model, args.batch, m - 1, max(2, args.repeats // 2) if big else args.repeats
      ),
      "denoise_step_ms": denoise_step_ms(model, m - 1, 20),
      "params": sum(p.numel() for p in model.parameters()),
    }
  out["matmul_gflops_after"] = matmul_gflops()
  text = json.dumps(out, indent=1)
  print(text)
  if args.json:
    with open(args.json, "w") as f:
      f.write(text)
  return 0


if __name__ == "__main__":
  sys.exit(main())
