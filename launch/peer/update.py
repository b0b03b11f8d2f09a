"""The update alone, as a PyTorch user would write it, for `adrl bench --experiment`: the
same networks, batch and thread count as the system's experiment configs, timed per update.

Networks per worker: an optional view-dependent MLP encoder (hidden layers, then a linear
+ LayerNorm + tanh bottleneck), then the task-dependent FC layers of an actor (tanh output)
and a critic (on features and action). An update is DDPG's: the critic's TD loss with the
target networks, one Adam step; the actor's -Q on the detached features, one Adam step;
the soft target update.

Modes:
  single   one network (DDPG);
  workers  --workers networks, each its own update on its own batch, one after another
           (ADRL's workers' stage, ACT-*);
  joint    ADRL's global stage: every worker's own update, and the global actor-critic on
           x = sum_w p_w h_w with p = softmax(g_w f_w) (eq:pool), h_w the worker actor's
           hidden FC layers, f_w = Q_w(z_w, mu_w(z_w)) (eq:critic); the global critic loss
           reaches g and the workers' FC layers, the global actor loss mu^c alone.
Prints one JSON line: {"mode": ..., "ms_per_update": ...}.
"""

import argparse
import json
import time

import torch
import torch.nn as nn


def mlp(i, hidden, o, out_act=None):
    layers = []
    for h in hidden:
        layers += [nn.Linear(i, h), nn.ReLU()]
        i = h
    layers.append(nn.Linear(i, o))
    if out_act is not None:
        layers.append(out_act)
    return nn.Sequential(*layers)


class Worker(nn.Module):
    def __init__(self, a):
        super().__init__()
        layers, d = [], a.obs_dim
        for h in a.encoder:
            layers += [nn.Linear(d, h), nn.ReLU()]
            d = h
        if a.bottleneck:
            layers += [nn.Linear(d, a.bottleneck), nn.LayerNorm(a.bottleneck), nn.Tanh()]
            d = a.bottleneck
        self.enc = nn.Sequential(*layers)
        self.feat = d
        self.actor_hidden = mlp(d, a.fc[:-1], a.fc[-1])
        self.actor_out = nn.Sequential(nn.ReLU(), nn.Linear(a.fc[-1], a.action_dim))
        self.critic = mlp(d + a.action_dim, a.fc, 1)

    def hidden(self, z):
        return torch.relu(self.actor_hidden(z))

    def act(self, z):
        return torch.tanh(self.actor_out(self.actor_hidden(z)))

    def q(self, z, a):
        return self.critic(torch.cat([z, a], 1))


class Learner:
    def __init__(self, net, a):
        self.net, self.target = net, Worker(a)
        self.target.load_state_dict(net.state_dict())
        critic = list(net.enc.parameters()) + list(net.critic.parameters())
        actor = list(net.actor_hidden.parameters()) + list(net.actor_out.parameters())
        self.copt = torch.optim.Adam(critic, lr=a.critic_lr)
        self.aopt = torch.optim.Adam(actor, lr=a.actor_lr)


def soft_update(target, net, tau):
    with torch.no_grad():
        for tp, p in zip(target.parameters(), net.parameters()):
            tp.lerp_(p, tau)


def worker_losses(l, b, gamma):
    s, a, r, s2, d = b
    with torch.no_grad():
        z2 = l.target.enc(s2)
        y = r + gamma * (1 - d) * l.target.q(z2, l.target.act(z2))
    z = l.net.enc(s)
    critic = (l.net.q(z, a) - y).pow(2).mean()
    return z, critic


def worker_update(l, b, a):
    z, critic = worker_losses(l, b, a.gamma)
    l.copt.zero_grad()
    critic.backward()
    l.copt.step()
    zd = z.detach()
    actor = -l.net.q(zd, l.net.act(zd)).mean()
    l.aopt.zero_grad()
    actor.backward()
    l.aopt.step()
    soft_update(l.target, l.net, a.tau)


class Global(nn.Module):
    def __init__(self, a, hidden, workers):
        super().__init__()
        self.g = nn.Parameter(torch.full((workers,), 0.1))
        self.actor = mlp(hidden, a.fc, a.action_dim, nn.Tanh())
        self.critic = mlp(hidden + a.action_dim, a.fc, 1)


def pool(ws, zs, g):
    hs, fs = [], []
    for w, z in zip(ws, zs):
        h = w.hidden(z)
        with torch.no_grad():
            act = w.act(z)
        hs.append(h)
        fs.append(w.q(z, act))
    p = torch.softmax(torch.cat(fs, 1) * g, 1)
    return sum(p[:, k : k + 1] * hs[k] for k in range(len(hs)))


def joint_update(learners, glob, gtarget, gcopt, gaopt, batches, ga, a):
    for l in learners:
        l.copt.zero_grad()
        l.aopt.zero_grad()
    gcopt.zero_grad()
    gaopt.zero_grad()
    zs, critic = [], 0
    for l, b in zip(learners, batches):
        z, c = worker_losses(l, b, a.gamma)
        zs.append(z.detach())
        critic = critic + c
    s, act, r, s2, d = batches[0]
    x = pool([l.net for l in learners], zs, glob.g)
    with torch.no_grad():
        z2s = [l.target.enc(b[3]) for l, b in zip(learners, batches)]
        x2 = pool([l.target for l in learners], z2s, gtarget.g)
        y = r + a.gamma * (1 - d) * gtarget.critic(torch.cat([x2, gtarget.actor(x2)], 1))
    gcritic = (glob.critic(torch.cat([x, ga], 1)) - y).pow(2).mean()
    (critic + gcritic).backward()
    for l in learners:
        l.copt.step()
    gcopt.step()
    actor = 0
    for l, z in zip(learners, zs):
        actor = actor - l.net.q(z, l.net.act(z)).mean()
    xd = x.detach()
    gactor = -glob.critic(torch.cat([xd, glob.actor(xd)], 1)).mean()
    (actor + gactor).backward()
    for l in learners:
        l.aopt.step()
        soft_update(l.target, l.net, a.tau)
    gaopt.step()
    soft_update(gtarget, glob, a.tau)


def batch(a):
    n = a.batch
    return (
        torch.randn(n, a.obs_dim),
        torch.rand(n, a.action_dim) * 2 - 1,
        torch.randn(n, 1),
        torch.randn(n, a.obs_dim),
        torch.zeros(n, 1),
    )


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--mode", choices=["single", "workers", "joint"], required=True)
    ap.add_argument("--obs-dim", type=int, required=True)
    ap.add_argument("--encoder", type=int, nargs="*", default=[])
    ap.add_argument("--bottleneck", type=int, default=0)
    ap.add_argument("--fc", type=int, nargs="+", default=[256, 256])
    ap.add_argument("--action-dim", type=int, default=3)
    ap.add_argument("--batch", type=int, default=100)
    ap.add_argument("--workers", type=int, default=4)
    ap.add_argument("--gamma", type=float, default=0.99)
    ap.add_argument("--tau", type=float, default=0.005)
    ap.add_argument("--actor-lr", type=float, default=3e-4)
    ap.add_argument("--critic-lr", type=float, default=3e-4)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--updates", type=int, default=200)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    workers = 1 if a.mode == "single" else a.workers
    learners = [Learner(Worker(a), a) for _ in range(workers)]
    batches = [batch(a) for _ in range(workers)]
    if a.mode == "joint":
        hidden = a.fc[-1]
        glob, gtarget = Global(a, hidden, workers), Global(a, hidden, workers)
        gtarget.load_state_dict(glob.state_dict())
        gcopt = torch.optim.Adam(list(glob.critic.parameters()) + [glob.g], lr=a.critic_lr)
        gaopt = torch.optim.Adam(glob.actor.parameters(), lr=a.actor_lr)
        ga = torch.rand(a.batch, a.action_dim) * 2 - 1

        def step():
            joint_update(learners, glob, gtarget, gcopt, gaopt, batches, ga, a)
    else:

        def step():
            for l, b in zip(learners, batches):
                worker_update(l, b, a)

    for _ in range(max(10, a.updates // 10)):
        step()
    t0 = time.perf_counter()
    for _ in range(a.updates):
        step()
    ms = (time.perf_counter() - t0) * 1e3 / a.updates
    print(json.dumps({"mode": a.mode, "ms_per_update": ms}))


if __name__ == "__main__":
    main()
