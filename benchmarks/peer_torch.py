"""The CPU peer, as its users run it: the real Diffusion Policy `TransformerForDiffusion`.

A worker for benchmarks/cpu_peer.py, run with a Python that has torch (and diffusers, einops), and
`--root` the root of a checkout of github.com/real-stanford/diffusion_policy: the model is
imported from that tree, nothing of it is copied here. It builds the paper's denoiser shape
(3 layers, 768 wide, 4 heads, 16 action tokens of 10-D, obs as condition, time as the first
condition token, causal attention, n_cond_layers=0: Diffusion Policy's transformer recipe) and
answers one JSON request per line on stdin with one JSON line on stdout:

  {"what": "train", "repeats": 3, "batch": 64}  AdamW steps (its get_optim_groups, lr 1e-4,
                                                betas 0.95/0.999) on an epsilon-prediction MSE
  {"what": "step", "repeats": 20}               one batch-1 denoising call (torch.inference_mode)
  {"dtype": "bfloat16"} in either runs it under torch.autocast("cpu", bfloat16)
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time

import torch


def build(root: str, cond_tokens: int):
  sys.path.insert(0, root)
  from diffusion_policy.model.diffusion.transformer_for_diffusion import TransformerForDiffusion

  return TransformerForDiffusion(
    input_dim=10,
    output_dim=10,
    horizon=16,
    n_obs_steps=cond_tokens,
    cond_dim=768,
    n_layer=3,
    n_head=4,
    n_emb=768,
    p_drop_emb=0.0,
    p_drop_attn=0.1,
    causal_attn=True,
    time_as_cond=True,
    obs_as_cond=True,
    n_cond_layers=0,
  )


def timed(fn, repeats: int, warmup: int) -> dict:
  for _ in range(warmup):
    fn()
  wall, cpu = [], []
  for _ in range(repeats):
    w, c = time.perf_counter(), time.process_time()
    fn()
    wall.append((time.perf_counter() - w) * 1e3)
    cpu.append((time.process_time() - c) * 1e3)
  return {"ms": statistics.median(wall), "cpu_ms": statistics.median(cpu), "all": wall}


def train(model, opt, cond_tokens: int, batch: int, repeats: int, autocast: bool) -> dict:
  model.train()
  x0, cond = torch.randn(batch, 16, 10), torch.randn(batch, cond_tokens, 768)

  def step():
    noise, t = torch.randn_like(x0), torch.randint(0, 50, (batch,))
    with torch.autocast("cpu", torch.bfloat16, enabled=autocast):
      pred = model(x0 + noise, t, cond)
    loss = torch.nn.functional.mse_loss(pred.float(), noise)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()

  return timed(step, repeats, warmup=1)


def denoise_step(model, cond_tokens: int, repeats: int, autocast: bool) -> dict:
  model.eval()
  x, cond, t = torch.randn(1, 16, 10), torch.randn(1, cond_tokens, 768), torch.tensor([20])

  def step():
    with torch.inference_mode(), torch.autocast("cpu", torch.bfloat16, enabled=autocast):
      model(x, t, cond)

  return timed(step, repeats, warmup=5)


def main() -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--root", required=True, help="a diffusion_policy checkout")
  parser.add_argument("--memory", type=int, default=3, help="condition tokens including time")
  args = parser.parse_args()
  torch.manual_seed(0)
  model = build(args.root, args.memory - 1)
  opt = torch.optim.AdamW(model.get_optim_groups(weight_decay=1e-3), lr=1e-4, betas=(0.95, 0.999))
  print(
    json.dumps(
      {
        "ready": True,
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "params": sum(p.numel() for p in model.parameters()),
      }
    ),
    flush=True,
  )
  for line in sys.stdin:
    req = json.loads(line)
    autocast = req.get("dtype") == "bfloat16"
    if req["what"] == "train":
      out = train(model, opt, args.memory - 1, req.get("batch", 64), req["repeats"], autocast)
    elif req["what"] == "step":
      out = denoise_step(model, args.memory - 1, req["repeats"], autocast)
    else:
      return 0
    print(json.dumps(out), flush=True)
  return 0


if __name__ == "__main__":
  sys.exit(main())
