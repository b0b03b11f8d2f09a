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

use adrl_config::Config;
use adrl_envs::{ObsShape, TaskShape};

/// What a network takes in: a stack of frames or of vectors.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NetInput {
    /// [B, channels (3 per stacked frame), side, side] in [0, 1].
    Pixels { channels: i64, side: i64 },
    /// [B, dim]: the stacked vectors side by side.
    Vector { dim: i64 },
}

/// Shapes of a worker's networks, derived from the config and the task.
#[derive(Debug, Clone, PartialEq)]
pub struct NetSpec {
    pub input: NetInput,
    pub conv_strides: Vec<i64>,
    pub conv_filters: i64,
    pub conv_kernel: i64,
    pub bottleneck: i64,
    /// Hidden layers of the encoder of vector inputs.
    pub vector_encoder: Vec<i64>,
    pub fc: Vec<i64>,
    pub action_dim: i64,
    /// `net.input_norm`: vector inputs standardised by their running statistics.
    pub input_norm: bool,
}

impl NetSpec {
    pub fn new(cfg: &Config, task: &TaskShape) -> NetSpec {
        let stack = cfg.env.frame_stack as i64;
        let input = match task.obs {
            ObsShape::Pixels { side } => NetInput::Pixels { channels: 3 * stack, side: side as i64 },
            ObsShape::Vector { dim } => NetInput::Vector { dim: stack * dim as i64 },
        };
        NetSpec {
            input,
            conv_strides: cfg.net.conv_strides.clone(),
            conv_filters: cfg.net.conv_filters,
            conv_kernel: cfg.net.conv_kernel,
            bottleneck: cfg.net.bottleneck,
            vector_encoder: cfg.net.vector_encoder.clone(),
            fc: cfg.net.fc.clone(),
            action_dim: task.action_dim as i64,
            input_norm: cfg.net.input_norm,
        }
    }

    fn conv_side(&self, side: i64) -> i64 {
        self.conv_strides.iter().fold(side, |side, &s| (side - self.conv_kernel) / s + 1)
    }

    /// Width of the encoder's output before any bottleneck.
    fn encoder_flat(&self) -> i64 {
        match self.input {
            NetInput::Pixels { side, .. } => self.conv_filters * self.conv_side(side) * self.conv_side(side),
            NetInput::Vector { dim } => self.vector_encoder.last().copied().unwrap_or(dim),
        }
    }

    /// Size of the encoder's output z (the view-dependent features).
    pub fn feature_dim(&self) -> i64 {
        if self.bottleneck > 0 { self.bottleneck } else { self.encoder_flat() }
    }

    /// Floats of one observation (a whole stack) of one view.
    pub fn input_len(&self) -> usize {
        match self.input {
            NetInput::Pixels { channels, side } => (channels * side * side) as usize,
            NetInput::Vector { dim } => dim as usize,
        }
    }

    /// A flat batch of observations as the network's input tensor.
    pub fn input_tensor(&self, obs: &[f32], batch: i64, device: Device) -> Tensor {
        let t = Tensor::from_slice(obs);
        match self.input {
            NetInput::Pixels { channels, side } => t.view([batch, channels, side, side]),
            NetInput::Vector { dim } => t.view([batch, dim]),
        }
        .to_device(device)
    }
}

/// The view-dependent layers: convolutions (pixels) or an MLP (vectors), then an optional
/// bottleneck (linear + LayerNorm + tanh).
#[derive(Debug)]
pub struct Encoder {
    convs: Vec<nn::Conv2D>,
    layers: Vec<nn::Linear>,
    bottleneck: Option<(nn::Linear, nn::LayerNorm)>,
    /// `net.input_norm` on a vector input.
    pub input_norm: Option<RunningNorm>,
}

impl Encoder {
    pub fn new(p: &nn::Path, spec: &NetSpec) -> Encoder {
        let mut convs = Vec::new();
        let mut layers = Vec::new();
        match spec.input {
            NetInput::Pixels { channels, .. } => {
                let mut c_in = channels;
                for (i, &s) in spec.conv_strides.iter().enumerate() {
                    let cfg = nn::ConvConfig { stride: s, ..Default::default() };
                    convs.push(nn::conv2d(p / format!("conv{i}"), c_in, spec.conv_filters, spec.conv_kernel, cfg));
                    c_in = spec.conv_filters;
                }
            }
            NetInput::Vector { dim } => {
                let mut d = dim;
                for (i, &h) in spec.vector_encoder.iter().enumerate() {
                    layers.push(nn::linear(p / format!("fc{i}"), d, h, Default::default()));
                    d = h;
                }
            }
        }
        let flat = spec.encoder_flat();
        let bottleneck = (spec.bottleneck > 0).then(|| {
            (
                nn::linear(p / "bottleneck", flat, spec.bottleneck, Default::default()),
                nn::layer_norm(p / "bottleneck_norm", vec![spec.bottleneck], Default::default()),
            )
        });
        Encoder { convs, layers, bottleneck, input_norm: RunningNorm::of_spec(p, spec, 1) }
    }

    /// Observations ([B, 3*stack, H, W] in [0,1], or [B, dim]) -> z [B, feature_dim].
    pub fn forward(&self, obs: &Tensor) -> Tensor {
        let mut x = match &self.input_norm {
            Some(norm) => norm.apply(&obs.unsqueeze(0)).squeeze_dim(0),
            None => obs.shallow_clone(),
        };
        for c in &self.convs {
            x = x.apply(c).relu();
        }
        for l in &self.layers {
            x = x.apply(l).relu();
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
            let init = fan_in_uniform(d);
            layers.push(nn::linear(
                p / format!("fc{i}"),
                d,
                h,
                nn::LinearConfig { ws_init: init, bs_init: Some(init), bias: true },
            ));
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
        self.head(&self.hidden(x))
    }

    /// Its variables (handles to the same tensors), layer by layer.
    pub fn variables(&self) -> Vec<Tensor> {
        self.layers
            .iter()
            .flat_map(|l| [Some(l.ws.shallow_clone()), l.bs.as_ref().map(|b| b.shallow_clone())])
            .flatten()
            .collect()
    }

    /// The hidden layers' output (after the last ReLU); the input itself without hidden layers.
    pub fn hidden(&self, x: &Tensor) -> Tensor {
        let mut x = x.shallow_clone();
        for l in &self.layers[..self.layers.len() - 1] {
            x = x.apply(l).relu();
        }
        x
    }

    /// The output layer on a hidden representation.
    pub fn head(&self, h: &Tensor) -> Tensor {
        h.apply(self.layers.last().expect("an output layer"))
    }

    /// Width of `hidden`'s output.
    pub fn hidden_dim(&self) -> i64 {
        self.layers.last().expect("an output layer").ws.size()[1]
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

/// What one actor process runs for a method.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ActorPlan {
    /// The camera it renders (0 front, 1 left, 2 right, 3 top).
    pub camera: usize,
    /// The worker network whose copy it evaluates each step, fed on `params/<actor>`;
    /// None when the learner picks its actions (central inference).
    pub network: Option<usize>,
    /// Which of that network's representations it reports as x^(w).
    pub features: FeatureSource,
}

/// Which representation of a state a worker reports as x^(w).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FeatureSource {
    /// The encoder's output z (view-dependent layers): FT-COMB, and ADRL's "encoder" routing.
    Encoder,
    /// The output of the actor's hidden FC (task-dependent) layers on z: ADRL as the paper
    /// states it.
    ActorHidden,
}

/// PyTorch's default initialisation of a linear layer (and of a convolution, with fan_in =
/// c_in k^2): weights and biases U(-1/sqrt(fan_in), 1/sqrt(fan_in)), as in the reference
/// DDPG/TD3 implementations (tch's nn::linear draws weights sqrt(6) times wider).
fn fan_in_uniform(fan_in: i64) -> nn::Init {
    let b = 1.0 / (fan_in as f64).sqrt();
    nn::Init::Uniform { lo: -b, up: b }
}

/// N independent linear layers applied at once (stacked weights, one batched matmul):
/// [N, B, in] -> [N, B, out]. Initialised per member as tch's `nn::linear`.
#[derive(Debug)]
pub struct EnsembleLinear {
    /// [N, in, out]
    pub ws: Tensor,
    /// [N, 1, out]
    pub bs: Tensor,
}

impl EnsembleLinear {
    pub fn new(p: &nn::Path, n: i64, input: i64, output: i64) -> EnsembleLinear {
        let init = fan_in_uniform(input);
        EnsembleLinear { ws: p.var("weight", &[n, input, output], init), bs: p.var("bias", &[n, 1, output], init) }
    }

    /// The small output layer of DDPG, so that initial actions and values start near zero.
    pub fn small(p: &nn::Path, n: i64, input: i64, output: i64) -> EnsembleLinear {
        let init = nn::Init::Uniform { lo: -3e-3, up: 3e-3 };
        EnsembleLinear { ws: p.var("weight", &[n, input, output], init), bs: p.var("bias", &[n, 1, output], init) }
    }

    pub fn forward(&self, x: &Tensor) -> Tensor {
        self.bs.baddbmm(x, &self.ws, 1.0, 1.0)
    }

    /// The same layer with `f` applied to each variable (weight, then bias).
    pub fn map(&self, f: &mut dyn FnMut(&Tensor) -> Tensor) -> EnsembleLinear {
        EnsembleLinear { ws: f(&self.ws), bs: f(&self.bs) }
    }
}

/// N MLPs at once: ReLU between the layers, a linear (small) output layer.
#[derive(Debug)]
pub struct EnsembleMlp {
    layers: Vec<EnsembleLinear>,
}

impl EnsembleMlp {
    pub fn new(p: &nn::Path, n: i64, input: i64, hidden: &[i64], output: i64) -> EnsembleMlp {
        let mut layers = Vec::new();
        let mut d = input;
        for (i, &h) in hidden.iter().enumerate() {
            layers.push(EnsembleLinear::new(&(p / format!("fc{i}")), n, d, h));
            d = h;
        }
        layers.push(EnsembleLinear::small(&(p / "out"), n, d, output));
        EnsembleMlp { layers }
    }

    pub fn forward(&self, x: &Tensor) -> Tensor {
        self.head(&self.hidden(x))
    }

    /// The hidden layers' output (after the last ReLU).
    pub fn hidden(&self, x: &Tensor) -> Tensor {
        let mut x = x.shallow_clone();
        for l in &self.layers[..self.layers.len() - 1] {
            x = l.forward(&x).relu();
        }
        x
    }

    pub fn head(&self, h: &Tensor) -> Tensor {
        self.layers.last().expect("an output layer").forward(h)
    }

    pub fn hidden_dim(&self) -> i64 {
        self.layers.last().expect("an output layer").ws.size()[1]
    }

    /// The same MLP with `f` applied to each variable, layer by layer.
    pub fn map(&self, f: &mut dyn FnMut(&Tensor) -> Tensor) -> EnsembleMlp {
        EnsembleMlp { layers: self.layers.iter().map(|l| l.map(f)).collect() }
    }

    /// Its variables (handles to the same tensors), layer by layer.
    pub fn variables(&self) -> Vec<Tensor> {
        self.layers.iter().flat_map(|l| [l.ws.shallow_clone(), l.bs.shallow_clone()]).collect()
    }
}

/// N view-dependent encoders at once: convolutions (each member's own) or stacked linear
/// layers, then the optional bottleneck (linear + LayerNorm + tanh), batched over members.
#[derive(Debug)]
pub struct EnsembleEncoder {
    input: NetInput,
    /// Conv weights [N, filters, c_in, k, k] and biases [N, filters], with their strides.
    convs: Vec<(Tensor, Tensor, i64)>,
    layers: Vec<EnsembleLinear>,
    bottleneck: Option<(EnsembleLinear, Tensor, Tensor)>,
    /// `net.input_norm` on vector inputs.
    pub input_norm: Option<RunningNorm>,
}

impl EnsembleEncoder {
    pub fn new(p: &nn::Path, spec: &NetSpec, n: i64) -> EnsembleEncoder {
        let mut convs = Vec::new();
        let mut layers = Vec::new();
        match spec.input {
            NetInput::Pixels { channels, .. } => {
                let (f, k) = (spec.conv_filters, spec.conv_kernel);
                let mut c_in = channels;
                for (i, &stride) in spec.conv_strides.iter().enumerate() {
                    let q = p / format!("conv{i}");
                    // [N, filters, ...]: member first like every variable (a member's blob is
                    // its slice).
                    let w = q.var("weight", &[n, f, c_in, k, k], fan_in_uniform(c_in * k * k));
                    let b = q.var("bias", &[n, f], fan_in_uniform(c_in * k * k));
                    convs.push((w, b, stride));
                    c_in = f;
                }
            }
            NetInput::Vector { dim } => {
                let mut d = dim;
                for (i, &h) in spec.vector_encoder.iter().enumerate() {
                    layers.push(EnsembleLinear::new(&(p / format!("fc{i}")), n, d, h));
                    d = h;
                }
            }
        }
        let bottleneck = (spec.bottleneck > 0).then(|| {
            let q = p / "bottleneck_norm";
            (
                EnsembleLinear::new(&(p / "bottleneck"), n, spec.encoder_flat(), spec.bottleneck),
                q.var("weight", &[n, 1, spec.bottleneck], nn::Init::Const(1.0)),
                q.var("bias", &[n, 1, spec.bottleneck], nn::Init::Const(0.0)),
            )
        });
        EnsembleEncoder { input: spec.input, convs, layers, bottleneck, input_norm: RunningNorm::of_spec(p, spec, n) }
    }

    /// Each member's own observations ([B, ...] each, N of them) -> z [N, B, feature_dim].
    pub fn forward(&self, obs: &[Tensor]) -> Tensor {
        let mut x = match self.input {
            NetInput::Pixels { .. } => {
                // One convolution per member on its own batch (kept in the replay's
                // channels-last layout): measured faster here than one grouped convolution
                // over [B, N*C, H, W] (oneDNN on this CPU); the linear layers after it are
                // batched.
                let outs: Vec<Tensor> = obs
                    .iter()
                    .enumerate()
                    .map(|(m, o)| {
                        let mut x = o.shallow_clone();
                        let m = m as i64;
                        for (w, bias, stride) in &self.convs {
                            x = x.conv2d(&w.get(m), Some(&bias.get(m)), [*stride, *stride], [0, 0], [1, 1], 1).relu();
                        }
                        x.flatten(1, -1)
                    })
                    .collect();
                Tensor::stack(&outs, 0)
            }
            NetInput::Vector { .. } => {
                let x = Tensor::stack(obs, 0);
                match &self.input_norm {
                    Some(norm) => norm.apply(&x),
                    None => x,
                }
            }
        };
        for l in &self.layers {
            x = l.forward(&x).relu();
        }
        match &self.bottleneck {
            Some((lin, w, b)) => {
                let h = lin.forward(&x);
                let f = h.size()[2];
                (h.layer_norm([f], None::<Tensor>, None::<Tensor>, 1e-5, false) * w + b).tanh()
            }
            None => x,
        }
    }

    /// The same encoder with `f` applied to each variable.
    pub fn map(&self, f: &mut dyn FnMut(&Tensor) -> Tensor) -> EnsembleEncoder {
        EnsembleEncoder {
            input: self.input,
            convs: self.convs.iter().map(|(w, b, stride)| (f(w), f(b), *stride)).collect(),
            layers: self.layers.iter().map(|l| l.map(f)).collect(),
            bottleneck: self.bottleneck.as_ref().map(|(l, w, b)| (l.map(f), f(w), f(b))),
            input_norm: self.input_norm.as_ref().map(|r| r.map(f)),
        }
    }
}

/// Running per-dimension mean and variance of N members' vector inputs, which `apply`
/// standardises them with. The statistics are variables of the encoder's store, so they
/// travel with the weights (parameter blobs, checkpoints, targets); no loss reaches them
/// (`apply` reads them detached, so Adam sees zero gradients and leaves them), and only
/// `observe` moves them: the learner folds in each training batch. Shapes: mean and var
/// [N, 1, D], count [N, 1, 1].
#[derive(Debug)]
pub struct RunningNorm {
    pub mean: Tensor,
    pub var: Tensor,
    pub count: Tensor,
}

/// Standardised inputs are clipped to this many standard deviations (as in Stable
/// Baselines' VecNormalize): a point seen for the first time cannot blow up a layer.
const NORM_CLIP: f64 = 10.0;
/// Samples the statistics remember: past it they follow the data as an exponential
/// average over the last ~1e6 inputs (and the count stays exact in f32).
const NORM_MEMORY: f64 = 1e6;

impl RunningNorm {
    /// The statistics of `spec`'s vector input for `n` members, if `net.input_norm` asks.
    fn of_spec(p: &nn::Path, spec: &NetSpec, n: i64) -> Option<RunningNorm> {
        let NetInput::Vector { dim } = spec.input else { return None };
        spec.input_norm.then(|| {
            let q = p / "input_norm";
            RunningNorm {
                mean: q.var("mean", &[n, 1, dim], nn::Init::Const(0.0)),
                var: q.var("var", &[n, 1, dim], nn::Init::Const(1.0)),
                count: q.var("count", &[n, 1, 1], nn::Init::Const(0.0)),
            }
        })
    }

    /// [N, B, D] -> the same standardised and clipped.
    pub fn apply(&self, x: &Tensor) -> Tensor {
        let (mean, var) = (self.mean.detach(), self.var.detach());
        ((x - mean) / (var + 1e-8).sqrt()).clamp(-NORM_CLIP, NORM_CLIP)
    }

    /// Fold a batch of each member's inputs ([N, B, D]) into its statistics (Chan et al.'s
    /// parallel update); with `weight` ([N] of 0 or 1) only the members marked 1.
    pub fn observe(&self, x: &Tensor, weight: Option<&Tensor>) {
        tch::no_grad(|| {
            let x = x.to_kind(Kind::Float);
            let b = x.size()[1] as f64;
            let batch_mean = x.mean_dim(1, true, Kind::Float);
            // (libtorch's var_dim runs a Welford pass in double: measured 3% of a keypoint
            // DDPG update; two float passes do.)
            let batch_var = (&x - &batch_mean).square().mean_dim(1, true, Kind::Float);
            let old = self.count.clamp_max((NORM_MEMORY - b).max(0.0));
            let total = &old + b;
            let delta = &batch_mean - &self.mean;
            let mean = &self.mean + &delta * b / &total;
            let m2 = &self.var * &old + batch_var * b + delta.square() * &old * b / &total;
            let var = m2 / &total;
            let keep = |new: Tensor, now: &Tensor| match weight {
                Some(w) => {
                    let w = w.view([-1, 1, 1]).to_kind(Kind::Float);
                    &w * new + (1.0 - &w) * now
                }
                None => new,
            };
            let (mean, var, count) = (keep(mean, &self.mean), keep(var, &self.var), keep(total, &self.count));
            self.mean.shallow_clone().copy_(&mean);
            self.var.shallow_clone().copy_(&var);
            self.count.shallow_clone().copy_(&count);
        });
    }

    /// Take `other`'s statistics (a target network's from the network it follows).
    pub fn copy_from(&self, other: &RunningNorm) {
        tch::no_grad(|| {
            self.mean.shallow_clone().copy_(&other.mean);
            self.var.shallow_clone().copy_(&other.var);
            self.count.shallow_clone().copy_(&other.count);
        });
    }

    /// The same statistics with `f` applied to each (mean, var, count).
    pub fn map(&self, f: &mut dyn FnMut(&Tensor) -> Tensor) -> RunningNorm {
        RunningNorm { mean: f(&self.mean), var: f(&self.var), count: f(&self.count) }
    }
}

/// N workers, each its own encoder + actor mu^(w) + critic Q^(w), with their parameters
/// stacked along a leading member dimension so that all N run in the same kernels (an
/// actor process runs one: N = 1). The encoder belongs to the critic's store (the critic
/// loss trains it; the actor sees detached features), so there are two stores: `critic`
/// (encoders + Q) and `actor` (mu). A member's parameter blob is its slice of every
/// variable, in `named_variables` order: exactly the variables of an N = 1 network.
pub struct WorkerNet {
    pub spec: NetSpec,
    pub members: usize,
    pub critic_vs: nn::VarStore,
    pub actor_vs: nn::VarStore,
    /// Every variable of each store in one buffer (`flatten_variables`).
    pub critic_flat: Tensor,
    pub actor_flat: Tensor,
    pub layers: WorkerLayers,
}

/// The layers of N stacked workers: what their forward passes use. `WorkerNet` owns one
/// over all its members; `WorkerNet::member_slice` makes one over some of them (views of the
/// same parameters) for the learner's member-parallel update.
#[derive(Debug)]
pub struct WorkerLayers {
    pub encoder: EnsembleEncoder,
    pub critic: EnsembleMlp,
    pub actor: EnsembleMlp,
}

impl WorkerLayers {
    /// Each member's observations ([B, ...], N of them) -> z [N, B, F].
    pub fn features(&self, obs: &[Tensor]) -> Tensor {
        self.encoder.forward(obs)
    }

    /// mu^(w)(z) in [-1, 1]: [N, B, A].
    pub fn act(&self, z: &Tensor) -> Tensor {
        self.actor.forward(z).tanh()
    }

    /// Q^(w)(z, a): [N, B, 1].
    pub fn q(&self, z: &Tensor, action: &Tensor) -> Tensor {
        self.critic.forward(&Tensor::cat(&[z, action], 2))
    }
}

/// Members `first..first + count` of a `WorkerNet`, as their own layers.
pub struct MemberSlice {
    pub layers: WorkerLayers,
    /// The slices' variables of each store in `WorkerLayers::map` order (encoder, Q; mu).
    pub critic_vars: Vec<Tensor>,
    pub actor_vars: Vec<Tensor>,
}

impl WorkerNet {
    pub fn new(spec: &NetSpec, members: usize, device: Device) -> WorkerNet {
        let n = members as i64;
        let critic_vs = nn::VarStore::new(device);
        let actor_vs = nn::VarStore::new(device);
        let feat = spec.feature_dim();
        let encoder = EnsembleEncoder::new(&(critic_vs.root() / "enc"), spec, n);
        let critic = EnsembleMlp::new(&(critic_vs.root() / "q"), n, feat + spec.action_dim, &spec.fc, 1);
        let actor = EnsembleMlp::new(&(actor_vs.root() / "mu"), n, feat, &spec.fc, spec.action_dim);
        let (critic_flat, actor_flat) = (flatten_variables(&critic_vs), flatten_variables(&actor_vs));
        let layers = WorkerLayers { encoder, critic, actor };
        WorkerNet { spec: spec.clone(), members, critic_vs, actor_vs, critic_flat, actor_flat, layers }
    }

    /// Each member's observations ([B, ...], N of them) -> z [N, B, F].
    pub fn features(&self, obs: &[Tensor]) -> Tensor {
        self.layers.features(obs)
    }

    /// mu^(w)(z) in [-1, 1]: [N, B, A].
    pub fn act(&self, z: &Tensor) -> Tensor {
        self.layers.act(z)
    }

    /// Q^(w)(z, a): [N, B, 1].
    pub fn q(&self, z: &Tensor, action: &Tensor) -> Tensor {
        self.layers.q(z, action)
    }

    /// Members `first..first + count` as layers of their own whose variables are views of
    /// this network's (every variable is member-first, so each slice is contiguous). With
    /// `leaves`, each slice is detached into an autograd leaf of its own: a loss on the slice
    /// puts its gradient on the slice's variables and nowhere else, so slices of different
    /// members can train in different threads at once (their graphs share nothing).
    pub fn member_slice(&self, first: usize, count: usize, leaves: bool) -> MemberSlice {
        let slice = |t: &Tensor| {
            let s = t.narrow(0, first as i64, count as i64);
            if leaves { s.detach().set_requires_grad(true) } else { s }
        };
        let (mut critic_vars, mut actor_vars) = (Vec::new(), Vec::new());
        let mut critic_side = |t: &Tensor| {
            let s = slice(t);
            critic_vars.push(s.shallow_clone());
            s
        };
        let encoder = self.layers.encoder.map(&mut critic_side);
        let critic = self.layers.critic.map(&mut critic_side);
        let actor = self.layers.actor.map(&mut |t: &Tensor| {
            let s = slice(t);
            actor_vars.push(s.shallow_clone());
            s
        });
        MemberSlice { layers: WorkerLayers { encoder, critic, actor }, critic_vars, actor_vars }
    }

    /// Size of x^(w) from `source`.
    pub fn reported_dim(&self, source: FeatureSource) -> i64 {
        match source {
            FeatureSource::Encoder => self.spec.feature_dim(),
            FeatureSource::ActorHidden => self.layers.actor.hidden_dim(),
        }
    }

    /// What an actor needs each step, for each member from its own observation stack
    /// (`NetSpec::input_len` floats): (x^(w) from `source`, a^(w) = mu^(w)(s),
    /// f_w = Q^(w)(s, a^(w))).
    pub fn evaluate_members(&self, obs: &[Vec<f32>], source: FeatureSource) -> Vec<(Vec<f32>, Vec<f32>, f32)> {
        let n = self.members as i64;
        let flat: Vec<f32> = obs.iter().flat_map(|o| o.iter().copied()).collect();
        tch::no_grad(|| {
            let input = self.spec.input_tensor(&flat, n, self.device());
            let z = self.features(&(0..n).map(|m| input.narrow(0, m, 1)).collect::<Vec<_>>());
            let h = self.layers.actor.hidden(&z);
            let a = self.layers.actor.head(&h).tanh();
            let f = self.q(&z, &a);
            let x = match source {
                FeatureSource::Encoder => z,
                FeatureSource::ActorHidden => h,
            };
            let (x, a, f) = (to_vec(&x), to_vec(&a), to_vec(&f));
            let (dx, da) = (x.len() / self.members, a.len() / self.members);
            (0..self.members)
                .map(|m| (x[m * dx..(m + 1) * dx].to_vec(), a[m * da..(m + 1) * da].to_vec(), f[m]))
                .collect()
        })
    }

    /// Fold each member's batch of inputs ([B, D] each, N of them) into its running input
    /// statistics (`net.input_norm`; nothing without it), for the members `weight` ([N] of
    /// 0 or 1) marks.
    pub fn observe_inputs(&self, obs: &[Tensor], weight: Option<&Tensor>) {
        if let Some(norm) = &self.layers.encoder.input_norm {
            norm.observe(&Tensor::stack(obs, 0), weight);
        }
    }

    /// `evaluate_members` of a one-member network (an actor's copy).
    pub fn evaluate(&self, obs: &[f32], source: FeatureSource) -> (Vec<f32>, Vec<f32>, f32) {
        self.evaluate_members(&[obs.to_vec()], source).remove(0)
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

    /// Parameters of one member (the blob an actor loads).
    pub fn num_params(&self) -> usize {
        (self.critic_flat.numel() + self.actor_flat.numel()) / self.members
    }

    /// Member `m`'s parameters as one f32 vector (its slice of every variable, in order).
    pub fn member_params(&self, m: usize) -> Vec<f32> {
        if self.members == 1 {
            let mut out = to_vec(&self.critic_flat);
            out.extend(to_vec(&self.actor_flat));
            return out;
        }
        let slices: Vec<Tensor> =
            self.named_variables().iter().map(|(_, t)| t.select(0, m as i64).reshape([-1])).collect();
        to_vec(&Tensor::cat(&slices, 0))
    }

    /// Load a blob into member `m`.
    pub fn load_member_params(&mut self, m: usize, flat: &[f32]) -> Result<()> {
        let per = self.num_params();
        if per != flat.len() {
            bail!(
                "parameter blob has {} floats, this network needs {per}: actor and learner configs differ",
                flat.len()
            );
        }
        let device = self.device();
        tch::no_grad(|| {
            if self.members == 1 {
                let nc = self.critic_flat.numel();
                self.critic_flat.copy_(&Tensor::from_slice(&flat[..nc]).to_device(device));
                self.actor_flat.copy_(&Tensor::from_slice(&flat[nc..]).to_device(device));
                return;
            }
            let mut off = 0;
            for (_, t) in self.named_variables() {
                let mut dst = t.select(0, m as i64);
                let k = dst.numel();
                dst.copy_(&Tensor::from_slice(&flat[off..off + k]).view(dst.size().as_slice()).to_device(device));
                off += k;
            }
        });
        Ok(())
    }

    /// Copy every member's parameters from a network of the same shape (targets).
    pub fn copy_from(&mut self, other: &WorkerNet) {
        tch::no_grad(|| {
            self.critic_flat.copy_(&other.critic_flat);
            self.actor_flat.copy_(&other.actor_flat);
        });
    }

    /// The encoders' variables (the view-dependent layers).
    pub fn encoder_variables(&self) -> Vec<(String, Tensor)> {
        sorted_variables(&self.critic_vs, "critic/").into_iter().filter(|(n, _)| n.contains("enc.")).collect()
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

/// Make this thread (and the threads it starts from now on, which inherit its floating-point
/// environment) flush denormal floats to zero, as `torch.set_flush_denormal(True)` does. A
/// saturated tanh actor backpropagates gradients of 1e-38 and below; on x86 every operation
/// on such a denormal takes a slow microcode path (measured: the keypoint learner's updates
/// slow down by ~40% once its actors saturate). Values below 1.2e-38 become 0: nothing a
/// float32 network can tell apart. Returns whether the CPU supports it.
pub fn flush_denormals() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        let mut csr: u32 = 0;
        // SAFETY: stmxcsr/ldmxcsr read and write this thread's SSE control register (every
        // x86_64 CPU has SSE2); setting FTZ (bit 15) and DAZ (bit 6) changes only how
        // denormals are treated.
        unsafe {
            std::arch::asm!("stmxcsr [{}]", in(reg) &mut csr, options(nostack));
            csr |= (1 << 15) | (1 << 6);
            std::arch::asm!("ldmxcsr [{}]", in(reg) &csr, options(nostack));
        }
        true
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Re-home every variable of `vs` into one contiguous buffer, in `sorted_variables` order,
/// and return the buffer: each variable becomes a view of it (`set_data`), so an optimiser
/// step, a target update or a parameter blob is a few operations on one tensor instead of
/// a few per layer (small networks are bound by per-operation overhead, not arithmetic).
pub fn flatten_variables(vs: &nn::VarStore) -> Tensor {
    let vars = sorted_variables(vs, "");
    let total: i64 = vars.iter().map(|(_, t)| t.numel() as i64).sum();
    let flat = Tensor::zeros([total], (Kind::Float, vs.device()));
    tch::no_grad(|| {
        for ((_, mut t), mut view) in vars.iter().map(|(n, t)| (n, t.shallow_clone())).zip(views_like(&flat, &vars)) {
            view.copy_(&t);
            t.set_data(&view);
        }
    });
    flat
}

/// Views of a flat buffer shaped like `params`, in their order.
fn views_like(buf: &Tensor, params: &[(String, Tensor)]) -> Vec<Tensor> {
    let mut off = 0;
    params
        .iter()
        .map(|(_, p)| {
            let n = p.numel() as i64;
            let v = buf.narrow(0, off, n).view(p.size().as_slice());
            off += n;
            v
        })
        .collect()
}

/// Soft target update on flat parameter buffers: target <- (1 - tau) target + tau source.
pub fn soft_update(target: &Tensor, source: &Tensor, tau: f64) {
    tch::no_grad(|| {
        let _ = target.shallow_clone().lerp_(source, tau);
    });
}

/// Adam written out so that its moments go into checkpoints with the weights. It runs on
/// the flat buffer of a store (`flatten_variables`): the first step moves every parameter's
/// gradient into one buffer too (autograd then accumulates into it in place), so a step is
/// about eight tensor operations whatever the number of layers.
pub struct Adam {
    pub lr: f64,
    beta1: f64,
    beta2: f64,
    eps: f64,
    pub steps: i64,
    /// The parameters, one buffer; `params` are views of it.
    flat: Tensor,
    params: Vec<(String, Tensor)>,
    /// The gradients, one buffer; each parameter's gradient is moved into its view.
    grad: Tensor,
    grad_views: Vec<Tensor>,
    m: Tensor,
    v: Tensor,
}

impl Adam {
    /// `flat`: the buffer of `flatten_variables`; `params`: the store's `sorted_variables`.
    pub fn new(flat: &Tensor, params: Vec<(String, Tensor)>, lr: f64) -> Adam {
        let grad = flat.zeros_like();
        let grad_views = views_like(&grad, &params);
        Adam {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            steps: 0,
            flat: flat.shallow_clone(),
            m: flat.zeros_like(),
            v: flat.zeros_like(),
            params,
            grad,
            grad_views,
        }
    }

    /// Move any gradient autograd created since the last call into the flat buffer. A
    /// parameter that never got a gradient keeps zeros there.
    fn home_gradients(&mut self) {
        tch::no_grad(|| {
            for ((_, p), view) in self.params.iter().zip(&self.grad_views) {
                let mut g = p.grad();
                if g.defined() && g.data_ptr() != view.data_ptr() {
                    view.shallow_clone().copy_(&g);
                    g.set_data(view);
                }
            }
        });
    }

    pub fn zero_grad(&mut self) {
        self.home_gradients();
        let _ = self.grad.zero_();
    }

    /// Scale all gradients so that their joint L2 norm is at most `max_norm`; returns the
    /// norm before scaling.
    pub fn clip_grad_norm(&mut self, max_norm: f64) -> f64 {
        self.home_gradients();
        tch::no_grad(|| {
            let total = self.grad.square().sum(Kind::Double).double_value(&[]).sqrt();
            if total > max_norm {
                let _ = self.grad.g_mul_scalar_(max_norm / (total + 1e-6));
            }
            total
        })
    }

    /// One Adam step on every parameter (those without a gradient see zeros).
    pub fn step(&mut self) {
        self.home_gradients();
        let step = self.next_step();
        if self.flat.device() == Device::Cpu {
            // SAFETY: the four buffers are distinct contiguous float tensors of one length
            // made in `new` (checked in `cpu_slice`), and nothing else uses them during the
            // step: autograd has no graph pending on the parameters (every loss is
            // backpropagated before its step) and this struct owns m, v and the gradient.
            unsafe {
                let (p, g) = (cpu_slice(&self.flat), cpu_slice(&self.grad));
                let (m, v) = (cpu_slice(&self.m), cpu_slice(&self.v));
                step.run_parallel(p, g, m, v, tch::get_num_threads().max(1) as usize);
            }
            return;
        }
        self.step_with_tensor_ops(&step);
    }

    /// The step on any device (a GPU store): the same arithmetic as the CPU kernel, in
    /// tensor ops (the test below holds the two equal on CPU).
    fn step_with_tensor_ops(&mut self, step: &AdamStep) {
        let (b1, b2) = (self.beta1, self.beta2);
        tch::no_grad(|| {
            let _ = self.m.lerp_(&self.grad, 1.0 - b1);
            let _ = self.v.lerp_(&self.grad.square(), 1.0 - b2);
            // sqrt(max(v, 1e-30)) rather than sqrt(v): MKL's vectorised sqrt takes a slow path
            // on zeros (the CPU kernel does not use it).
            let denom = self.v.clamp_min(1e-30).sqrt_().g_mul_scalar_(step.inv_sqrt_c2 as f64).g_add_scalar_(self.eps);
            let _ = self.flat.addcdiv_(&(&self.m * (-(step.lr_c1 as f64))), &denom);
        });
    }

    /// Count one more step and return its coefficients.
    fn next_step(&mut self) -> AdamStep {
        self.steps += 1;
        let (b1, b2) = (self.beta1, self.beta2);
        AdamStep {
            b1: b1 as f32,
            b2: b2 as f32,
            a1: (1.0 - b1) as f32,
            a2: (1.0 - b2) as f32,
            lr_c1: (self.lr / (1.0 - b1.powi(self.steps as i32))) as f32,
            inv_sqrt_c2: (1.0 / (1.0 - b2.powi(self.steps as i32)).sqrt()) as f32,
            eps: self.eps as f32,
        }
    }

    /// One step to be taken slice by slice (`AdamSlices::step`), on CPU: the step count
    /// moves on now, as `step` would move it. The flat gradient buffer is not used: each
    /// slice brings its own gradient.
    pub fn slices_for_next_step(&mut self) -> AdamSlices {
        assert_eq!(self.flat.device(), Device::Cpu, "a step by slices runs on CPU stores");
        let step = self.next_step();
        let addr = |t: &Tensor| t.data_ptr() as usize;
        AdamSlices { step, p: addr(&self.flat), m: addr(&self.m), v: addr(&self.v), len: self.flat.numel() }
    }

    /// Per-parameter views of a moment buffer.
    fn moment_views(&self, buf: &Tensor) -> Vec<Tensor> {
        views_like(buf, &self.params)
    }

    /// Moments and step count, named under `prefix`, for a checkpoint.
    pub fn state(&self, prefix: &str) -> Vec<(String, Tensor)> {
        let mut out = vec![(format!("{prefix}.steps"), Tensor::from_slice(&[self.steps]))];
        let (m, v) = (self.moment_views(&self.m), self.moment_views(&self.v));
        for (i, (n, _)) in self.params.iter().enumerate() {
            out.push((format!("{prefix}.m.{n}"), m[i].shallow_clone()));
            out.push((format!("{prefix}.v.{n}"), v[i].shallow_clone()));
        }
        out
    }

    pub fn load_state(&mut self, prefix: &str, saved: &std::collections::HashMap<String, Tensor>) -> Result<()> {
        let get = |k: &str| saved.get(k).ok_or_else(|| anyhow::anyhow!("checkpoint lacks '{k}'"));
        self.steps = get(&format!("{prefix}.steps"))?.int64_value(&[0]);
        let (m, v) = (self.moment_views(&self.m), self.moment_views(&self.v));
        tch::no_grad(|| -> Result<()> {
            for (i, (n, _)) in self.params.iter().enumerate() {
                for (buf, which) in [(&m[i], "m"), (&v[i], "v")] {
                    let src = get(&format!("{prefix}.{which}.{n}"))?;
                    if src.size() != buf.size() {
                        bail!(
                            "checkpoint '{prefix}.{which}.{n}' has shape {:?}, the network {:?}",
                            src.size(),
                            buf.size()
                        );
                    }
                    buf.shallow_clone().copy_(src);
                }
            }
            Ok(())
        })
    }
}

/// The coefficients of one Adam step, for the fused CPU pass.
#[derive(Debug, Clone, Copy)]
struct AdamStep {
    b1: f32,
    b2: f32,
    /// 1 - beta1 and 1 - beta2, computed in double: 1 - (0.999 as f32) is 4.7e-5 off.
    a1: f32,
    a2: f32,
    /// lr / (1 - beta1^t): the first moment's bias correction folded into the rate.
    lr_c1: f32,
    /// 1 / sqrt(1 - beta2^t): the second moment's.
    inv_sqrt_c2: f32,
    eps: f32,
}

impl AdamStep {
    /// One pass over p, g, m, v: m <- b1 m + (1 - b1) g; v <- b2 v + (1 - b2) g^2;
    /// p <- p - lr_c1 m / (sqrt(v) inv_sqrt_c2 + eps). libtorch's tensor ops make about
    /// eight passes for the same step (lerp, square, lerp, clamp, sqrt, scale, add,
    /// addcdiv), each reading or writing the whole store; this loop reads each buffer once
    /// and writes three, and the compiler vectorises it (no bounds checks in the zip).
    fn run(&self, p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32]) {
        let (b1, b2, a1, a2) = (self.b1, self.b2, self.a1, self.a2);
        for (((p, &g), m), v) in p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
            let mi = b1 * *m + a1 * g;
            let vi = b2 * *v + a2 * g * g;
            *m = mi;
            *v = vi;
            *p -= self.lr_c1 * mi / (vi.sqrt() * self.inv_sqrt_c2 + self.eps);
        }
    }

    /// `run` over `threads` contiguous chunks at once (large stores only: a thread costs
    /// ~20 us to start, a 64k-float chunk ~30 us to update).
    fn run_parallel(&self, p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], threads: usize) {
        const MIN_CHUNK: usize = 1 << 16;
        let threads = threads.min(p.len() / MIN_CHUNK).max(1);
        if threads == 1 {
            return self.run(p, g, m, v);
        }
        let chunk = p.len().div_ceil(threads);
        let parts = p.chunks_mut(chunk).zip(g.chunks(chunk)).zip(m.chunks_mut(chunk)).zip(v.chunks_mut(chunk));
        run_parts(parts.collect(), |(((p, g), m), v)| self.run(p, g, m, v));
    }
}

/// `work` on every part at once, one thread per part; this thread takes the last part
/// itself. The others start with this thread's floating-point environment (the learner's
/// denormal flushing included). For the fused passes over large buffers, split in parts of
/// a thread's worth (a thread costs ~20-50 us to start).
pub fn run_parts<T: Send>(mut parts: Vec<T>, work: impl Fn(T) + Sync) {
    let Some(own) = parts.pop() else { return };
    std::thread::scope(|scope| {
        for part in parts {
            scope.spawn(|| work(part));
        }
        work(own);
    });
}

/// One Adam step over a CPU store, to be taken in parts: each part is a contiguous slice of
/// the store (a `MemberSlice` variable) with its own gradient, and parts of different
/// threads may run at once. Holds the buffers' addresses only (so it can go to threads).
#[derive(Debug, Clone, Copy)]
pub struct AdamSlices {
    step: AdamStep,
    p: usize,
    m: usize,
    v: usize,
    len: usize,
}

impl AdamSlices {
    /// Step the parameters that `slice` views with `slice`'s gradient (zeros without one,
    /// as `Adam::step` treats a parameter without a gradient).
    ///
    /// # Safety
    /// `slice` must view this step's store, the `Adam` must outlive the call, and no other
    /// thread may step, read or write the same elements (or their moments) meanwhile.
    pub unsafe fn step(&self, slice: &Tensor) {
        let (start, n) = ((slice.data_ptr() as usize).wrapping_sub(self.p) / 4, slice.numel());
        assert!(
            slice.device() == Device::Cpu
                && slice.kind() == Kind::Float
                && slice.is_contiguous()
                && slice.data_ptr() as usize >= self.p
                && start + n <= self.len,
            "a slice stepped by Adam must be a contiguous part of its store"
        );
        let grad = slice.grad();
        let grad = if grad.defined() { grad.contiguous() } else { slice.zeros_like() };
        // SAFETY: start..start + n lies in the store and its moments (checked above; the three
        // buffers have one length), the gradient is a tensor of n floats of its own, and the
        // caller guarantees that nothing else touches these elements.
        unsafe {
            let at = |base: usize| std::slice::from_raw_parts_mut((base as *mut f32).add(start), n);
            let g = std::slice::from_raw_parts(grad.data_ptr() as *const f32, n);
            self.step.run(at(self.p), g, at(self.m), at(self.v));
        }
    }
}

/// A new contiguous CPU float tensor of `shape` whose elements `fill` writes, in memory
/// order: for inputs built element by element, without a second copy through a Vec.
pub fn filled_cpu_tensor(shape: &[i64], fill: impl FnOnce(&mut [f32])) -> Tensor {
    let t = Tensor::empty(shape, (Kind::Float, Device::Cpu));
    // SAFETY: the tensor was just made and nothing else refers to it.
    fill(unsafe { cpu_slice(&t) });
    t
}

/// The elements of a contiguous CPU float tensor as a mutable slice.
///
/// # Safety
/// The caller must make sure no other slice or tensor operation touches the buffer while the
/// slice lives.
#[allow(clippy::mut_from_ref)]
unsafe fn cpu_slice(t: &Tensor) -> &mut [f32] {
    assert!(
        t.device() == Device::Cpu && t.kind() == Kind::Float && t.is_contiguous(),
        "the fused CPU passes need a contiguous CPU float tensor"
    );
    // SAFETY: a contiguous float tensor holds numel f32 values from data_ptr (the caller
    // guarantees exclusive access).
    unsafe { std::slice::from_raw_parts_mut(t.data_ptr() as *mut f32, t.numel()) }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flushing_denormals_turns_them_into_zeros_in_this_thread_and_its_children() {
        // Its own thread: the setting must not leak into other tests.
        std::thread::spawn(|| {
            let tiny = Tensor::from_slice(&[1e-39f32, 3e-39, 1e-30]);
            let before = Vec::<f32>::try_from(&tiny * 0.5).unwrap();
            assert!(before[0] > 0.0 && before[1] > 0.0, "denormals survive by default: {before:?}");
            if !flush_denormals() {
                return; // not x86_64: nothing to check
            }
            let after = Vec::<f32>::try_from(&tiny * 0.5).unwrap();
            assert_eq!(&after[..2], &[0.0, 0.0], "flushed in this thread");
            assert!((after[2] - 5e-31).abs() < 1e-36, "normal floats untouched: {after:?}");
            let child = std::thread::spawn(|| Vec::<f32>::try_from(Tensor::from_slice(&[2e-39f32]) * 0.5).unwrap());
            assert_eq!(child.join().unwrap(), vec![0.0], "a thread started after it inherits it");
        })
        .join()
        .unwrap();
    }

    fn spec() -> NetSpec {
        NetSpec {
            input: NetInput::Pixels { channels: 6, side: 24 },
            conv_strides: vec![2, 2, 1],
            conv_filters: 8,
            conv_kernel: 3,
            bottleneck: 16,
            vector_encoder: vec![],
            fc: vec![32, 16],
            action_dim: 3,
            input_norm: false,
        }
    }

    #[test]
    fn paper_sized_worker_has_the_documented_parameter_count() {
        let mut cfg = Config::default();
        cfg.env.frame_size = 84;
        let task = TaskShape { action_dim: 3, obs: ObsShape::Pixels { side: 84 } };
        let net = WorkerNet::new(&NetSpec::new(&cfg, &task), 1, Device::Cpu);
        // 84 -> 41 -> 39 -> 37; 32*37*37 = 43808 features feed FC 600 in both heads
        // (26.3M weights each): the paper's sizes make a 53M-parameter worker.
        assert_eq!(net.spec.feature_dim(), 43_808);
        let expected_fc = 2 * 43_808 * 600;
        assert!(net.num_params() > expected_fc && net.num_params() < expected_fc + 1_000_000, "{}", net.num_params());
    }

    #[test]
    fn flat_params_round_trip_between_two_networks() {
        let a = WorkerNet::new(&spec(), 1, Device::Cpu);
        let mut b = WorkerNet::new(&spec(), 1, Device::Cpu);
        let obs = vec![0.5f32; 6 * 24 * 24];
        let e = FeatureSource::Encoder;
        assert_ne!(a.evaluate(&obs, e).2, b.evaluate(&obs, e).2);
        b.load_member_params(0, &a.member_params(0)).unwrap();
        assert_eq!(a.evaluate(&obs, e), b.evaluate(&obs, e));
        assert!(b.load_member_params(0, &[0.0; 3]).unwrap_err().to_string().contains("configs differ"));
    }

    fn vector_spec() -> NetSpec {
        NetSpec { input: NetInput::Vector { dim: 10 }, vector_encoder: vec![12], ..spec() }
    }

    #[test]
    fn every_member_of_an_ensemble_computes_what_a_one_member_network_with_its_parameters_does() {
        // Grouped convolutions and batched matmuls must keep the members apart: member m of
        // a 3-member network equals a 1-member network loaded with member m's blob.
        for spec in [spec(), vector_spec()] {
            let group = WorkerNet::new(&spec, 3, Device::Cpu);
            let obs: Vec<Vec<f32>> = (0..3)
                .map(|m| (0..spec.input_len()).map(|i| ((i * 7 + m * 13) % 17) as f32 / 17.0).collect())
                .collect();
            for source in [FeatureSource::Encoder, FeatureSource::ActorHidden] {
                let together = group.evaluate_members(&obs, source);
                for m in 0..3 {
                    let mut one = WorkerNet::new(&spec, 1, Device::Cpu);
                    assert_eq!(one.num_params(), group.num_params());
                    one.load_member_params(m, &group.member_params(m)).unwrap_or_else(|e| panic!("{e}"));
                    let alone = one.evaluate(&obs[m], source);
                    for (x, y) in together[m].0.iter().zip(&alone.0).chain(together[m].1.iter().zip(&alone.1)) {
                        assert!((x - y).abs() < 1e-5, "member {m}: {x} vs {y}");
                    }
                    assert!((together[m].2 - alone.2).abs() < 1e-5);
                }
                // ... and members differ (independent initialisations).
                assert_ne!(together[0].1, together[1].1);
            }
            // Loading a blob into one member leaves the others alone.
            let mut g2 = WorkerNet::new(&spec, 3, Device::Cpu);
            let before = g2.member_params(2);
            g2.load_member_params(1, &group.member_params(0)).unwrap();
            assert_eq!(g2.member_params(1), group.member_params(0));
            assert_eq!(g2.member_params(2), before);
        }
    }

    #[test]
    fn the_fused_adam_pass_computes_adams_formula_and_splits_into_chunks_exactly() {
        let n = 300_001;
        let rand = |seed: i64| {
            tch::manual_seed(seed);
            Tensor::randn([n], (Kind::Float, Device::Cpu))
        };
        let (p, g, m) = (rand(1), rand(2), rand(3) * 0.1);
        let v = rand(4).square() * 0.01;
        let _ = v.narrow(0, 0, 1000).zero_();
        let step = AdamStep {
            b1: 0.9,
            b2: 0.999,
            a1: 0.1,
            a2: 0.001,
            lr_c1: 1e-3 / 0.19,
            inv_sqrt_c2: 1.0 / 0.001999f32.sqrt(),
            eps: 1e-8,
        };
        // Reference in double precision with libtorch's ops.
        let d = |t: &Tensor| t.to_kind(Kind::Double);
        let m_ref = d(&m) * 0.9 + d(&g) * 0.1;
        let v_ref = d(&v) * 0.999 + d(&g).square() * 0.001;
        let p_ref = d(&p) - &m_ref * step.lr_c1 as f64 / (v_ref.sqrt() * step.inv_sqrt_c2 as f64 + 1e-8);
        let (mut p1, g1, mut m1, mut v1) = (to_vec(&p), to_vec(&g), to_vec(&m), to_vec(&v));
        let (mut p2, mut m2, mut v2) = (p1.clone(), m1.clone(), v1.clone());
        step.run(&mut p1, &g1, &mut m1, &mut v1);
        step.run_parallel(&mut p2, &g1, &mut m2, &mut v2, 3);
        assert_eq!((&p1, &m1, &v1), (&p2, &m2, &v2), "chunks change the result");
        // Float rounding, relative to the sizes of the terms that are added (they may cancel).
        let step_ref = d(&p) - &p_ref;
        let scales = [d(&p).abs() + step_ref.abs(), d(&m).abs() * 0.9 + d(&g).abs() * 0.1, v_ref.shallow_clone()];
        for ((got, want), scale) in [(&p1, &p_ref), (&m1, &m_ref), (&v1, &v_ref)].into_iter().zip(scales) {
            let err = Tensor::from_slice(got).to_kind(Kind::Double) - want;
            let excess = err.abs() - &scale * 1e-6;
            let worst = excess.max().double_value(&[]);
            assert!(worst <= 1e-12, "an element is off by {worst} more than float rounding allows");
        }
    }

    #[test]
    fn input_norm_learns_each_members_statistics_and_travels_with_its_parameters() {
        let spec = NetSpec { input: NetInput::Vector { dim: 4 }, vector_encoder: vec![8], input_norm: true, ..spec() };
        let net = WorkerNet::new(&spec, 2, Device::Cpu);
        let (mean, sd) = ([1.0f32, -2.0, 0.0, 5.0], [0.5f32, 2.0, 1.0, 0.1]);
        let (mean_t, sd_t) = (Tensor::from_slice(&mean), Tensor::from_slice(&sd));
        tch::manual_seed(3);
        // Member 0 sees its data in batches of 100; member 1's batches are left out.
        let only_first = Tensor::from_slice(&[1f32, 0.0]);
        for _ in 0..60 {
            let x = Tensor::randn([100, 4], (Kind::Float, Device::Cpu)) * &sd_t + &mean_t;
            net.observe_inputs(&[x, Tensor::zeros([100, 4], (Kind::Float, Device::Cpu))], Some(&only_first));
        }
        let norm = net.layers.encoder.input_norm.as_ref().expect("input_norm");
        let (m, v, c) = (to_vec(&norm.mean), to_vec(&norm.var), to_vec(&norm.count));
        for d in 0..4 {
            assert!((m[d] - mean[d]).abs() < 0.05 * sd[d].max(1.0), "mean {d}: {}", m[d]);
            assert!((v[d] / (sd[d] * sd[d]) - 1.0).abs() < 0.1, "variance {d}: {}", v[d]);
            assert_eq!((m[4 + d], v[4 + d]), (0.0, 1.0), "member 1 was not observed");
        }
        assert_eq!((c[0], c[1]), (6000.0, 0.0));
        // Standardised inputs: mean 0, unit variance, for the member that learnt them.
        let x = Tensor::randn([2000, 4], (Kind::Float, Device::Cpu)) * &sd_t + &mean_t;
        let z = norm.apply(&Tensor::stack(&[x.shallow_clone(), x.shallow_clone()], 0)).get(0);
        let (zm, zs) = (to_vec(&z.mean_dim(0, false, Kind::Float)), to_vec(&z.std_dim(0, true, false)));
        assert!(zm.iter().all(|x| x.abs() < 0.1) && zs.iter().all(|s| (s - 1.0).abs() < 0.1), "{zm:?} {zs:?}");
        // An actor's one-member copy gets them with the weights and acts the same.
        let mut actor = WorkerNet::new(&spec, 1, Device::Cpu);
        actor.load_member_params(0, &net.member_params(0)).unwrap();
        let obs = vec![1.5f32, -1.0, 0.3, 5.05];
        let (_, a_actor, q_actor) = actor.evaluate(&obs, FeatureSource::Encoder);
        let (_, a_net, q_net) = net.evaluate_members(&[obs.clone(), obs], FeatureSource::Encoder).remove(0);
        assert_eq!((a_actor, q_actor), (a_net, q_net));
        // No loss moves them: Adam steps on a loss through the normalised input leave them.
        let mut opt = Adam::new(&net.critic_flat, sorted_variables(&net.critic_vs, ""), 1e-2);
        for _ in 0..5 {
            opt.zero_grad();
            let z = net.features(&[x.shallow_clone(), x.shallow_clone()]);
            net.q(&z, &Tensor::zeros([2, 2000, 3], (Kind::Float, Device::Cpu))).square().mean(Kind::Float).backward();
            opt.step();
        }
        assert_eq!((to_vec(&norm.mean), to_vec(&norm.var)), (m, v));
    }

    /// The tensor-op step (taken on a GPU) and the CPU kernel move the same parameters by
    /// the same amounts over several steps, including a parameter without a gradient.
    #[test]
    fn adam_on_any_device_steps_as_the_cpu_kernel_does() {
        let first = WorkerNet::new(&spec(), 1, Device::Cpu);
        let (params, start) = (first.member_params(0), to_vec(&first.actor_flat));
        let run = |tensor_ops: bool| {
            let mut net = WorkerNet::new(&spec(), 1, Device::Cpu);
            net.load_member_params(0, &params).unwrap();
            let mut opt = Adam::new(&net.actor_flat, sorted_variables(&net.actor_vs, ""), 1e-2);
            let x = Tensor::ones([1, 4, 16], (Kind::Float, Device::Cpu));
            for _ in 0..5 {
                opt.zero_grad();
                (net.act(&x) - 0.5).square().mean(Kind::Float).backward();
                if tensor_ops {
                    opt.home_gradients();
                    let step = opt.next_step();
                    opt.step_with_tensor_ops(&step);
                } else {
                    opt.step();
                }
            }
            to_vec(&net.actor_flat)
        };
        let (kernel, ops) = (run(false), run(true));
        let gap = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
        assert!(gap(&kernel, &start) > 1e-3, "the steps did not move the parameters");
        assert!(gap(&kernel, &ops) < 1e-5, "the two steps differ by {}", gap(&kernel, &ops));
    }

    #[test]
    fn adam_moves_parameters_downhill() {
        let net = WorkerNet::new(&spec(), 1, Device::Cpu);
        let mut opt = Adam::new(&net.actor_flat, sorted_variables(&net.actor_vs, ""), 1e-2);
        let x = Tensor::ones([1, 4, 16], (Kind::Float, Device::Cpu));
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
