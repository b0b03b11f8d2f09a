//! The networks of the paper's Figure 1, with tch (libtorch).
//!
//! A worker = view-dependent encoder (conv layers, ReLU; optional bottleneck) + task-dependent
//! FC layers for its actor mu^(w) and critic Q^(w) (DDPG). The encoder belongs to the critic's
//! variable store (the critic loss trains it; the actor sees detached features), so each
//! worker has two stores: `critic` (encoder + Q) and `actor` (mu). The global network has the
//! same FC architecture on the pooled state x_k (eq:pool).

use anyhow::{Result, bail};
use tch::nn;
use tch::{Device, Kind, Tensor};

use crate::config::Config;

/// Shapes of a worker's networks, derived from the config and the task.
#[derive(Debug, Clone, PartialEq)]
pub struct NetSpec {
    pub in_channels: i64,
    pub frame_size: i64,
    pub conv_strides: Vec<i64>,
    pub conv_filters: i64,
    pub conv_kernel: i64,
    pub bottleneck: i64,
    pub fc: Vec<i64>,
    pub action_dim: i64,
}

impl NetSpec {
    pub fn new(cfg: &Config, action_dim: usize) -> NetSpec {
        NetSpec {
            in_channels: 3 * cfg.env.frame_stack as i64,
            frame_size: cfg.env.frame_size as i64,
            conv_strides: cfg.net.conv_strides.clone(),
            conv_filters: cfg.net.conv_filters,
            conv_kernel: cfg.net.conv_kernel,
            bottleneck: cfg.net.bottleneck,
            fc: cfg.net.fc.clone(),
            action_dim: action_dim as i64,
        }
    }

    fn conv_side(&self) -> i64 {
        self.conv_strides.iter().fold(self.frame_size, |side, &s| (side - self.conv_kernel) / s + 1)
    }

    /// Size of x^(w), the features the attention pools.
    pub fn feature_dim(&self) -> i64 {
        if self.bottleneck > 0 { self.bottleneck } else { self.conv_filters * self.conv_side() * self.conv_side() }
    }
}

#[derive(Debug)]
pub struct Encoder {
    convs: Vec<nn::Conv2D>,
    bottleneck: Option<(nn::Linear, nn::LayerNorm)>,
}

impl Encoder {
    pub fn new(p: &nn::Path, spec: &NetSpec) -> Encoder {
        let mut convs = Vec::new();
        let mut c_in = spec.in_channels;
        for (i, &s) in spec.conv_strides.iter().enumerate() {
            let cfg = nn::ConvConfig { stride: s, ..Default::default() };
            convs.push(nn::conv2d(p / format!("conv{i}"), c_in, spec.conv_filters, spec.conv_kernel, cfg));
            c_in = spec.conv_filters;
        }
        let flat = spec.conv_filters * spec.conv_side() * spec.conv_side();
        let bottleneck = (spec.bottleneck > 0).then(|| {
            (
                nn::linear(p / "bottleneck", flat, spec.bottleneck, Default::default()),
                nn::layer_norm(p / "bottleneck_norm", vec![spec.bottleneck], Default::default()),
            )
        });
        Encoder { convs, bottleneck }
    }

    /// [B, 3*stack, H, W] in [0,1] -> x^(w) [B, feature_dim].
    pub fn forward(&self, obs: &Tensor) -> Tensor {
        let mut x = obs.shallow_clone();
        for c in &self.convs {
            x = x.apply(c).relu();
        }
        let x = x.flatten(1, -1);
        match &self.bottleneck {
            Some((lin, norm)) => x.apply(lin).apply(norm).tanh(),
            None => x,
        }
    }
}

/// FC layers with ReLU between them (paper: 600, 400), then a linear output.
#[derive(Debug)]
pub struct Mlp {
    layers: Vec<nn::Linear>,
}

impl Mlp {
    pub fn new(p: &nn::Path, input: i64, hidden: &[i64], output: i64) -> Mlp {
        let mut layers = Vec::new();
        let mut d = input;
        for (i, &h) in hidden.iter().enumerate() {
            layers.push(nn::linear(p / format!("fc{i}"), d, h, Default::default()));
            d = h;
        }
        // Small last layer, as in DDPG, so initial actions and values start near zero.
        let init = nn::Init::Uniform { lo: -3e-3, up: 3e-3 };
        layers.push(nn::linear(
            p / "out",
            d,
            output,
            nn::LinearConfig { ws_init: init, bs_init: Some(init), bias: true },
        ));
        Mlp { layers }
    }

    pub fn forward(&self, x: &Tensor) -> Tensor {
        let n = self.layers.len();
        let mut x = x.shallow_clone();
        for (i, l) in self.layers.iter().enumerate() {
            x = x.apply(l);
            if i + 1 < n {
                x = x.relu();
            }
        }
        x
    }
}

/// Actor head: a = tanh(mlp(x)) in [-1, 1]^action_dim.
pub fn policy(mlp: &Mlp, features: &Tensor) -> Tensor {
    mlp.forward(features).tanh()
}

/// Critic head: Q(x, a) of shape [B, 1].
pub fn value(mlp: &Mlp, features: &Tensor, action: &Tensor) -> Tensor {
    mlp.forward(&Tensor::cat(&[features, action], 1))
}

/// One worker w: encoder + actor mu^(w) + critic Q^(w).
pub struct WorkerNet {
    pub spec: NetSpec,
    pub critic_vs: nn::VarStore,
    pub actor_vs: nn::VarStore,
    pub encoder: Encoder,
    pub critic: Mlp,
    pub actor: Mlp,
}

impl WorkerNet {
    pub fn new(spec: &NetSpec, device: Device) -> WorkerNet {
        let critic_vs = nn::VarStore::new(device);
        let actor_vs = nn::VarStore::new(device);
        let feat = spec.feature_dim();
        let encoder = Encoder::new(&(critic_vs.root() / "enc"), spec);
        let critic = Mlp::new(&(critic_vs.root() / "q"), feat + spec.action_dim, &spec.fc, 1);
        let actor = Mlp::new(&(actor_vs.root() / "mu"), feat, &spec.fc, spec.action_dim);
        WorkerNet { spec: spec.clone(), critic_vs, actor_vs, encoder, critic, actor }
    }

    pub fn features(&self, obs: &Tensor) -> Tensor {
        self.encoder.forward(obs)
    }

    pub fn act(&self, features: &Tensor) -> Tensor {
        policy(&self.actor, features)
    }

    pub fn q(&self, features: &Tensor, action: &Tensor) -> Tensor {
        value(&self.critic, features, action)
    }

    /// What an actor needs each step: (x^(w), a^(w) = mu^(w)(s), f_w = Q^(w)(s, a^(w))).
    pub fn evaluate(&self, obs_chw: &[f32]) -> (Vec<f32>, Vec<f32>, f32) {
        tch::no_grad(|| {
            let s = self.spec.frame_size;
            let obs = Tensor::from_slice(obs_chw).view([1, self.spec.in_channels, s, s]).to_device(self.device());
            let x = self.features(&obs);
            let a = self.act(&x);
            let f = self.q(&x, &a);
            (to_vec(&x), to_vec(&a), f.double_value(&[0, 0]) as f32)
        })
    }

    pub fn device(&self) -> Device {
        self.critic_vs.device()
    }

    /// Every variable in one fixed order: the layout of the parameter blob.
    pub fn named_variables(&self) -> Vec<(String, Tensor)> {
        let mut v = sorted_variables(&self.critic_vs, "critic/");
        v.extend(sorted_variables(&self.actor_vs, "actor/"));
        v
    }

    pub fn num_params(&self) -> usize {
        self.named_variables().iter().map(|(_, t)| t.numel()).sum()
    }

    /// Copy all parameters into one f32 vector (memcpy speed; save_to_stream is far slower).
    pub fn flat_params(&self) -> Vec<f32> {
        let vars = self.named_variables();
        let mut out = Vec::with_capacity(vars.iter().map(|(_, t)| t.numel()).sum());
        for (_, t) in vars {
            out.extend(to_vec(&t));
        }
        out
    }

    pub fn load_flat_params(&mut self, flat: &[f32]) -> Result<()> {
        let vars = self.named_variables();
        let total: usize = vars.iter().map(|(_, t)| t.numel()).sum();
        if total != flat.len() {
            bail!(
                "parameter blob has {} floats, this network needs {total}: actor and learner configs differ",
                flat.len()
            );
        }
        let mut off = 0;
        tch::no_grad(|| {
            for (_, mut t) in vars {
                let n = t.numel();
                let src = Tensor::from_slice(&flat[off..off + n]).view(t.size().as_slice()).to_device(t.device());
                t.copy_(&src);
                off += n;
            }
        });
        Ok(())
    }

    /// Conv weights only (the view-dependent layers).
    pub fn conv_variables(&self) -> Vec<(String, Tensor)> {
        sorted_variables(&self.critic_vs, "critic/").into_iter().filter(|(n, _)| n.contains("enc.conv")).collect()
    }
}

pub fn sorted_variables(vs: &nn::VarStore, prefix: &str) -> Vec<(String, Tensor)> {
    // VarStore::variables() is a HashMap: sort so every process agrees on one layout.
    let mut v: Vec<(String, Tensor)> = vs.variables().into_iter().map(|(n, t)| (format!("{prefix}{n}"), t)).collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

pub fn to_vec(t: &Tensor) -> Vec<f32> {
    let t = t.detach().to_device(Device::Cpu).to_kind(Kind::Float).contiguous().view(-1);
    Vec::<f32>::try_from(&t).expect("float tensor")
}

/// Soft target update: target <- (1 - tau) target + tau source.
pub fn soft_update(target: &nn::VarStore, source: &nn::VarStore, tau: f64) {
    tch::no_grad(|| {
        let src = source.variables();
        for (name, mut t) in target.variables() {
            let s = &src[&name];
            t.copy_(&(&t * (1.0 - tau) + s * tau));
        }
    });
}

/// Adam written out so that its moments go into checkpoints with the weights.
pub struct Adam {
    pub lr: f64,
    beta1: f64,
    beta2: f64,
    eps: f64,
    pub steps: i64,
    params: Vec<(String, Tensor)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
}

impl Adam {
    pub fn new(params: Vec<(String, Tensor)>, lr: f64) -> Adam {
        let m = params.iter().map(|(_, p)| p.zeros_like()).collect();
        let v = params.iter().map(|(_, p)| p.zeros_like()).collect();
        Adam { lr, beta1: 0.9, beta2: 0.999, eps: 1e-8, steps: 0, params, m, v }
    }

    pub fn zero_grad(&mut self) {
        for (_, p) in self.params.iter_mut() {
            p.zero_grad();
        }
    }

    /// Scale all gradients so that their joint L2 norm is at most `max_norm`; returns the
    /// norm before scaling.
    pub fn clip_grad_norm(&mut self, max_norm: f64) -> f64 {
        tch::no_grad(|| {
            let grads: Vec<Tensor> = self.params.iter().map(|(_, p)| p.grad()).filter(|g| g.defined()).collect();
            let total: f64 = grads.iter().map(|g| g.square().sum(Kind::Double).double_value(&[])).sum::<f64>().sqrt();
            if total > max_norm {
                for mut g in grads {
                    let _ = g.g_mul_scalar_(max_norm / (total + 1e-6));
                }
            }
            total
        })
    }

    /// One Adam step on every parameter that has a gradient.
    pub fn step(&mut self) {
        self.steps += 1;
        let (b1, b2) = (self.beta1, self.beta2);
        let c1 = 1.0 - b1.powi(self.steps as i32);
        let c2 = 1.0 - b2.powi(self.steps as i32);
        tch::no_grad(|| {
            for (i, (_, p)) in self.params.iter_mut().enumerate() {
                let g = p.grad();
                if !g.defined() {
                    continue;
                }
                let _ = self.m[i].g_mul_scalar_(b1).g_add_(&(&g * (1.0 - b1)));
                let _ = self.v[i].g_mul_scalar_(b2).g_add_(&(&g * &g * (1.0 - b2)));
                let update = (&self.m[i] / c1) / ((&self.v[i] / c2).sqrt() + self.eps) * self.lr;
                let _ = p.g_sub_(&update);
            }
        });
    }

    /// Moments and step count, named under `prefix`, for a checkpoint.
    pub fn state(&self, prefix: &str) -> Vec<(String, Tensor)> {
        let mut out = vec![(format!("{prefix}.steps"), Tensor::from_slice(&[self.steps]))];
        for (i, (n, _)) in self.params.iter().enumerate() {
            out.push((format!("{prefix}.m.{n}"), self.m[i].shallow_clone()));
            out.push((format!("{prefix}.v.{n}"), self.v[i].shallow_clone()));
        }
        out
    }

    pub fn load_state(&mut self, prefix: &str, saved: &std::collections::HashMap<String, Tensor>) -> Result<()> {
        let get = |k: &str| saved.get(k).ok_or_else(|| anyhow::anyhow!("checkpoint lacks '{k}'"));
        self.steps = get(&format!("{prefix}.steps"))?.int64_value(&[0]);
        tch::no_grad(|| -> Result<()> {
            for (i, (n, _)) in self.params.iter().enumerate() {
                for (buf, which) in [(&mut self.m[i], "m"), (&mut self.v[i], "v")] {
                    let src = get(&format!("{prefix}.{which}.{n}"))?;
                    if src.size() != buf.size() {
                        bail!(
                            "checkpoint '{prefix}.{which}.{n}' has shape {:?}, the network {:?}",
                            src.size(),
                            buf.size()
                        );
                    }
                    buf.copy_(src);
                }
            }
            Ok(())
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec() -> NetSpec {
        NetSpec {
            in_channels: 6,
            frame_size: 24,
            conv_strides: vec![2, 2, 1],
            conv_filters: 8,
            conv_kernel: 3,
            bottleneck: 16,
            fc: vec![32, 16],
            action_dim: 3,
        }
    }

    #[test]
    fn paper_sized_worker_has_the_documented_parameter_count() {
        let mut cfg = Config::default();
        cfg.env.frame_size = 84;
        let net = WorkerNet::new(&NetSpec::new(&cfg, 3), Device::Cpu);
        // 84 -> 41 -> 39 -> 37; 32*37*37 = 43808 features feed FC 600 in both heads
        // (26.3M weights each): the paper's sizes make a 53M-parameter worker.
        assert_eq!(net.spec.feature_dim(), 43_808);
        let expected_fc = 2 * 43_808 * 600;
        assert!(net.num_params() > expected_fc && net.num_params() < expected_fc + 1_000_000, "{}", net.num_params());
    }

    #[test]
    fn flat_params_round_trip_between_two_networks() {
        let a = WorkerNet::new(&spec(), Device::Cpu);
        let mut b = WorkerNet::new(&spec(), Device::Cpu);
        let obs = vec![0.5f32; 6 * 24 * 24];
        assert_ne!(a.evaluate(&obs).2, b.evaluate(&obs).2);
        b.load_flat_params(&a.flat_params()).unwrap();
        assert_eq!(a.evaluate(&obs), b.evaluate(&obs));
        assert!(b.load_flat_params(&[0.0; 3]).unwrap_err().to_string().contains("configs differ"));
    }

    #[test]
    fn adam_moves_parameters_downhill() {
        let net = WorkerNet::new(&spec(), Device::Cpu);
        let mut opt = Adam::new(sorted_variables(&net.actor_vs, ""), 1e-2);
        let x = Tensor::ones([4, 16], (Kind::Float, Device::Cpu));
        let loss = || (net.act(&x) - 0.5).square().mean(Kind::Float).double_value(&[]);
        let before = loss();
        for _ in 0..50 {
            opt.zero_grad();
            (net.act(&x) - 0.5).square().mean(Kind::Float).backward();
            opt.step();
        }
        assert!(loss() < before * 0.1, "{before} -> {}", loss());
    }
}
