"""PyTorch reference of the ImitDiff action head (tools/ twin of src/model/dit.rs and src/diffusion/mod.rs).

The decoder is torch.nn.TransformerDecoder(TransformerDecoderLayer(batch_first, norm_first, gelu)), so its
state_dict keys are the ones the runtime loads. Samplers: EDM through k-diffusion's sample_heun / sample_euler,
DDPM and DDIM through diffusers' schedulers, CTM written here after sony/ctm (no package ships it). All noise is
injected, because PyTorch's RNG stream cannot be reproduced in Rust.
"""
import contextlib
import importlib.util
import math
import os
import sys
import types

import torch
from torch import nn

# diffusers first: it probes for optional packages, and must not see the torchvision stub made below.
import diffusers.schedulers.scheduling_ddpm as ddpm_module
from diffusers import DDIMScheduler, DDPMScheduler


def load_k_diffusion_sampling():
    """k_diffusion.sampling without the package's __init__ (which imports its training stack: clean-fid, wandb,
    torchvision and more). Only sampling.py and utils.py are executed; utils' image helpers need torchvision, which
    is stubbed because nothing here calls them."""
    if "k_diffusion.sampling" in sys.modules:
        return sys.modules["k_diffusion.sampling"]
    spec = importlib.util.find_spec("k_diffusion")
    if spec is None:
        raise ImportError("pip install --no-deps k-diffusion==0.1.1.post1 (see tools/requirements.txt)")
    pkg = types.ModuleType("k_diffusion")
    pkg.__path__ = [os.path.dirname(spec.origin)]
    pkg.__spec__ = spec
    sys.modules.setdefault("k_diffusion", pkg)
    if importlib.util.find_spec("torchvision") is None:
        tv = types.ModuleType("torchvision")
        tr = types.ModuleType("torchvision.transforms")
        tr.functional = types.ModuleType("torchvision.transforms.functional")
        tv.transforms = tr
        sys.modules.update({"torchvision": tv, "torchvision.transforms": tr, "torchvision.transforms.functional": tr.functional})
    from k_diffusion import sampling

    return sampling


class TimestepEmbedder(nn.Module):
    """DiT's TimestepEmbedder: cos-first sinusoid over /half, then Linear -> SiLU -> Linear."""

    def __init__(self, width, freq_dim):
        super().__init__()
        self.freq_dim = freq_dim
        self.mlp = nn.Sequential(nn.Linear(freq_dim, width), nn.SiLU(), nn.Linear(width, width))

    def forward(self, t):
        half = self.freq_dim // 2
        freqs = torch.exp(-math.log(10000) * torch.arange(half, dtype=torch.float32, device=t.device) / half)
        args = t[:, None].float() * freqs[None]
        return self.mlp(torch.cat([torch.cos(args), torch.sin(args)], dim=-1))


class ActionHead(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg
        d, a = cfg["width"], cfg["action_dim"]
        self.input_emb = nn.Linear(a, d)
        self.pos_emb = nn.Parameter(torch.zeros(1, cfg["chunk_len"], d))
        self.cond_proj = nn.Linear(cfg["feature_dim"], d)
        self.camera_emb = nn.Parameter(torch.zeros(cfg["cameras"], d))
        self.proprio_emb = nn.Sequential(nn.Linear(cfg["proprio_dim"], d), nn.Mish(), nn.Linear(d, d))
        self.t_embedder = TimestepEmbedder(d, cfg["time_embed_dim"])
        if cfg["student"]:
            self.s_embedder = TimestepEmbedder(d, cfg["time_embed_dim"])
        layer = nn.TransformerDecoderLayer(d, cfg["heads"], cfg["mlp_ratio"] * d, dropout=0.0, activation="gelu",
                                           batch_first=True, norm_first=True)
        self.decoder = nn.TransformerDecoder(layer, cfg["depth"])
        self.ln_f = nn.LayerNorm(d)
        self.head = nn.Linear(d, a)

    def forward(self, x, t, f_sem, proprio, s=None):
        """The raw network F. t (and s) are [B] time inputs before time_input_scale (c_noise, or the timestep)."""
        c = self.cfg
        b = x.shape[0]
        cond = self.cond_proj(f_sem).view(b, c["cameras"], c["tokens_per_camera"], -1) + self.camera_emb[None, :, None]
        tokens = [cond.flatten(1, 2), self.proprio_emb(proprio)[:, None]]
        tokens.append(self.t_embedder(t * c["time_input_scale"])[:, None])
        if c["student"]:
            tokens.append(self.s_embedder(s * c["time_input_scale"])[:, None])
        h = self.decoder(self.input_emb(x) + self.pos_emb, torch.cat(tokens, 1))
        return self.head(self.ln_f(h))


def edm_scalings(sigma, sigma_data=0.5):
    s2 = sigma**2 + sigma_data**2
    return sigma_data**2 / s2, sigma * sigma_data / s2**0.5, 1 / s2**0.5, torch.log(sigma) / 4


def edm_denoiser(net, f_sem, proprio, sigma_data=0.5):
    """NVlabs/edm EDMPrecond around the raw network, in k-diffusion's model(x, sigma) form."""

    def denoise(x, sigma):
        c_skip, c_out, c_in, c_noise = edm_scalings(sigma, sigma_data)
        bc = lambda v: v.view(-1, 1, 1)
        return bc(c_skip) * x + bc(c_out) * net(bc(c_in) * x, c_noise, f_sem, proprio)

    return denoise


@contextlib.contextmanager
def injected(module, name, noises):
    """Replaces module.name (randn_like / randn_tensor) by a function that returns the given noises in order."""
    original = getattr(module, name)
    it = iter(noises)
    setattr(module, name, lambda *a, **k: next(it).clone())
    try:
        yield
    finally:
        setattr(module, name, original)


def sample_edm(net, f_sem, proprio, noise, steps, solver="heun", s_churn=0.0, sigma_min=0.002, sigma_max=80.0, rho=7.0):
    """EDM through k-diffusion; noise[0] starts the chain, noise[1:] feeds the churn of every step."""
    kd = load_k_diffusion_sampling()
    sigmas = kd.get_sigmas_karras(steps, sigma_min, sigma_max, rho)
    x = noise[0] * sigmas[0]
    model = edm_denoiser(net, f_sem, proprio)
    rest = list(noise[1:]) if s_churn > 0 else [torch.zeros_like(noise[0])] * steps
    with injected(kd.torch, "randn_like", rest):
        if solver == "heun":
            return kd.sample_heun(model, x, sigmas, disable=True, s_churn=s_churn)
        return kd.sample_euler(model, x, sigmas, disable=True, s_churn=s_churn)


def karras(n, sigma_min, sigma_max, rho):
    ramp = torch.linspace(0, 1, n, dtype=torch.float64)
    s = (sigma_max ** (1 / rho) + ramp * (sigma_min ** (1 / rho) - sigma_max ** (1 / rho))) ** rho
    return torch.cat([s, torch.zeros(1, dtype=torch.float64)])


def sample_ctm(net, f_sem, proprio, noise, steps, gamma=0.0, sigma_min=0.002, sigma_max=80.0, rho=7.0,
               sigma_data=0.5, clip_denoised=False):
    """sony/ctm's gamma multistep sampler (sample_gamma_multistep_) with the EDM inner scalings:
    G(x, t, s) = (s/t) x + (1 - s/t) (c_skip(t) x + c_out(t) F(c_in(t) x, c_noise(t), c_noise(s)))."""
    levels = karras(steps + 1, sigma_min, sigma_max, rho)
    b = noise.shape[1]
    x = noise[0] * levels[0].float()
    k = 1
    for i in range(steps):
        t, tn = levels[i], levels[i + 1]
        s = (1 - gamma**2) ** 0.5 * (tn - sigma_min) + sigma_min
        c_skip, c_out, c_in, c_noise = edm_scalings(t, sigma_data)
        tt = torch.full((b,), float(c_noise), device=x.device)
        ss = torch.full((b,), float(torch.log(s) / 4), device=x.device)
        f = net(x * float(c_in), tt, f_sem, proprio, ss)
        r = float(s / t)
        x_hat = r * x + (1 - r) * (float(c_skip) * x + float(c_out) * f)
        if clip_denoised:
            x_hat = x_hat.clamp(-1, 1)
        if i + 1 < steps and gamma > 0:
            x = x_hat + float(max(tn**2 - s**2, 0.0) ** 0.5) * noise[k]
            k += 1
        else:
            x = x_hat
    return x


def diffusers_scheduler(kind, steps, train_steps=100):
    common = dict(num_train_timesteps=train_steps, beta_schedule="squaredcos_cap_v2", clip_sample=True,
                  prediction_type="epsilon")
    if kind == "ddpm":
        sched = DDPMScheduler(variance_type="fixed_small", **common)
    else:
        sched = DDIMScheduler(set_alpha_to_one=True, steps_offset=0, **common)
    sched.set_timesteps(steps)
    return sched


def sample_diffusers(kind, net, f_sem, proprio, noise, steps):
    """DDPM or DDIM exactly as diffusers steps them; DDPM's per-step noise comes from noise[1:]."""
    sched = diffusers_scheduler(kind, steps)
    x = noise[0].clone()
    b = x.shape[0]
    with injected(ddpm_module, "randn_tensor", list(noise[1:])):
        for t in sched.timesteps:
            eps = net(x, torch.full((b,), float(t), device=x.device), f_sem, proprio)
            x = sched.step(eps, t, x, **({} if kind == "ddpm" else {"eta": 0.0})).prev_sample
    return x
