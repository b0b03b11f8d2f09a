"""The peer of `adrl bench --peer`: the same 4-view acting and training loop written the way
a Python user would (mujoco's Python renderer, torch, multiprocessing with pipes), on the
same MJCF model and the same network sizes, so the two can be timed side by side.

One process per camera steps its own MuJoCo instance (action repeat x frame skip mj_step
calls), renders its camera, runs its worker network (encoder, actor, critic) and sends
the frame and features through a pipe; the main process stores frames and runs DDPG
updates (batch 32, every worker) at the configured rate. Prints one JSON line.
"""

import argparse
import collections
import json
import os
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn as nn  # noqa: E402
from multiprocessing import Pipe, Process  # noqa: E402


def encoder(c_in, side, filters, strides, kernel, bottleneck):
    layers, c, s = [], c_in, side
    for st in strides:
        layers += [nn.Conv2d(c, filters, kernel, stride=st), nn.ReLU()]
        c, s = filters, (s - kernel) // st + 1
    layers.append(nn.Flatten())
    flat = filters * s * s
    if bottleneck:
        layers += [nn.Linear(flat, bottleneck), nn.LayerNorm(bottleneck), nn.Tanh()]
        return nn.Sequential(*layers), bottleneck
    return nn.Sequential(*layers), flat


def mlp(i, hidden, o):
    layers = []
    for h in hidden:
        layers += [nn.Linear(i, h), nn.ReLU()]
        i = h
    layers.append(nn.Linear(i, o))
    return nn.Sequential(*layers)


class Worker(nn.Module):
    def __init__(self, a):
        super().__init__()
        self.enc, feat = encoder(3 * a.stack, a.size, a.filters, a.strides, a.kernel, a.bottleneck)
        self.actor = mlp(feat, a.fc, a.action_dim)
        self.critic = mlp(feat + a.action_dim, a.fc, 1)

    def act(self, x):
        return torch.tanh(self.actor(x))

    def q(self, x, a):
        return self.critic(torch.cat([x, a], 1))


def actor_main(conn, xml, camera, a, seed):
    torch.set_num_threads(1)
    rng = np.random.default_rng(seed)
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    renderer = mujoco.Renderer(model, a.size, a.size)
    net = Worker(a)
    stack = collections.deque(maxlen=a.stack)

    def observe():
        renderer.update_scene(data, camera=camera)
        frame = renderer.render()
        stack.append(frame)
        while len(stack) < a.stack:
            stack.append(frame)
        obs = torch.from_numpy(np.concatenate(list(stack), axis=2)).permute(2, 0, 1).float().div(255).unsqueeze(0)
        with torch.no_grad():
            x = net.enc(obs)
            wa = net.act(x)
            q = net.q(x, wa)
        return frame, x[0].numpy(), wa[0].numpy(), float(q)

    mujoco.mj_resetData(model, data)
    frame, x, wa, q = observe()
    steps = 0
    while True:
        eps = conn.recv()
        if eps is None:
            break
        action = np.clip(wa + eps * rng.standard_normal(wa.shape), -1, 1)
        data.ctrl[:] = action
        for _ in range(a.substeps):
            mujoco.mj_step(model, data)
        steps += 1
        fallen = data.qpos[1] + 1.25 < 0.7 or abs(data.qpos[2]) > 0.5
        if fallen or steps >= a.max_steps:
            mujoco.mj_resetData(model, data)
            stack.clear()
            steps = 0
        frame, x, wa, q = observe()
        conn.send((frame.tobytes(), x.tobytes(), action.astype(np.float32).tobytes(), q, float(data.qvel[0])))
    renderer.close()


def run(a, xmls, updates_per_tick):
    torch.set_num_threads(1)
    pipes, procs = [], []
    for w in range(a.actors):
        parent, child = Pipe()
        p = Process(target=actor_main, args=(child, xmls[w], a.cameras[w], a, w))
        p.start()
        pipes.append(parent)
        procs.append(p)
    cap, side = a.replay, a.size
    frames = np.zeros((a.actors, cap, side, side, 3), np.uint8)
    actions = np.zeros((a.actors, cap, a.action_dim), np.float32)
    rewards = np.zeros((a.actors, cap, 1), np.float32)
    learners = []
    for _ in range(a.actors):
        net, target = Worker(a), Worker(a)
        target.load_state_dict(net.state_dict())
        copt = torch.optim.Adam(list(net.enc.parameters()) + list(net.critic.parameters()), lr=1e-3)
        aopt = torch.optim.Adam(net.actor.parameters(), lr=1e-4)
        learners.append((net, target, copt, aopt))

    def stacked(w, idx):
        ks = [np.maximum(idx - j, 0) for j in reversed(range(a.stack))]
        f = np.concatenate([frames[w, k] for k in ks], axis=3)  # B,H,W,3*stack
        return torch.from_numpy(f).permute(0, 3, 1, 2).float().div(255)

    def update(w, n):
        net, target, copt, aopt = learners[w]
        idx = np.random.randint(1, n, size=32)
        s, s2 = stacked(w, idx - 1), stacked(w, idx)
        act, r = torch.from_numpy(actions[w, idx]), torch.from_numpy(rewards[w, idx])
        with torch.no_grad():
            x2 = target.enc(s2)
            y = r + 0.99 * target.q(x2, target.act(x2))
        loss = (net.q(net.enc(s), act) - y).pow(2).mean()
        copt.zero_grad()
        loss.backward()
        copt.step()
        x = net.enc(s).detach()
        aloss = -net.q(x, net.act(x)).mean()
        aopt.zero_grad()
        aloss.backward()
        aopt.step()
        with torch.no_grad():
            for tp, p in zip(target.parameters(), net.parameters()):
                tp.mul_(1 - a.tau).add_(a.tau * p)

    budget, t0 = 0.0, None
    for tick in range(a.warmup + a.ticks):
        if tick == a.warmup:
            t0 = time.perf_counter()
        for p in pipes:
            p.send(0.3)
        i = tick % cap
        for w, p in enumerate(pipes):
            fb, _xb, ab, _q, vx = p.recv()
            frames[w, i] = np.frombuffer(fb, np.uint8).reshape(side, side, 3)
            actions[w, i] = np.frombuffer(ab, np.float32)
            rewards[w, i] = vx
        if tick >= 64:
            budget += updates_per_tick
            while budget >= 1.0:
                budget -= 1.0
                for w in range(a.actors):
                    update(w, min(tick, cap - 1))
    rate = a.ticks / (time.perf_counter() - t0)
    for p in pipes:
        p.send(None)
    for p in procs:
        p.join()
    return rate


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--xml", nargs="+", required=True, help="one MJCF file per actor")
    ap.add_argument("--cameras", nargs="+", required=True)
    ap.add_argument("--size", type=int, default=48)
    ap.add_argument("--stack", type=int, default=3)
    ap.add_argument("--substeps", type=int, default=16)
    ap.add_argument("--filters", type=int, default=32)
    ap.add_argument("--strides", type=int, nargs="+", default=[2, 2, 2])
    ap.add_argument("--kernel", type=int, default=3)
    ap.add_argument("--bottleneck", type=int, default=50)
    ap.add_argument("--fc", type=int, nargs="+", default=[600, 400])
    ap.add_argument("--action-dim", type=int, default=3)
    ap.add_argument("--max-steps", type=int, default=100)
    ap.add_argument("--replay", type=int, default=20000)
    ap.add_argument("--tau", type=float, default=0.005)
    ap.add_argument("--ticks", type=int, default=300)
    ap.add_argument("--warmup", type=int, default=80)
    ap.add_argument("--updates-per-tick", type=float, default=0.5)
    a = ap.parse_args()
    a.actors = len(a.xml)
    xmls = [open(p).read() for p in a.xml]
    acting = run(a, xmls, 0.0)
    training = run(a, xmls, a.updates_per_tick)
    print(json.dumps({"acting_only": acting, "acting_training": training, "torch": torch.__version__, "mujoco": mujoco.__version__}))
    sys.stdout.flush()


if __name__ == "__main__":
    main()
