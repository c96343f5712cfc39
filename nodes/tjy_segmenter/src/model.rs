//! TJYRoad-Net (paper §3) in burn: an encoder–decoder over raw points.
//!
//! - **Input**: per point the features of [`crate::data::features`] → shared MLP → 8.
//! - **Encoder**: per stage a TFC block ([`Heb`]) then random sampling by `sub_ratio`
//!   (N/4, N/16, …). Random sampling is a prefix of a random permutation, made by the data
//!   side ([`crate::data`]), so every level is a prefix of the one above and the network
//!   only gathers by index. Pooling to the next level: max over each kept point's K
//!   neighbours.
//! - **TFC block** = RCE ([`Rce`]: MSNS over several k, DWM weights from distance and the
//!   angle between the centre normal and the offset, eq. 4 encoding → MLP) + CAU ([`Cau`]:
//!   multi-head attention over the neighbours, local per head then global across heads) in
//!   the hierarchical expansion block: shared MLP, RCE+CAU, RCE+CAU over dilated
//!   neighbourhoods (2, 4, 6), shared MLP, residual merge with the input.
//! - **Decoder**: nearest-neighbour upsampling + skip concatenation + shared MLP per stage.
//! - **Head**: 3 FC layers with dropout.
//!
//! Every component has a switch in [`NetConfig`]: with all off this is RandLA-Net's
//! dilated residual block with attentive pooling (the baseline). Tensors are channels-last.

use crate::config::{Neighbourhood, NetConfig, IN_FEATURES};
use burn::module::Module;
use burn::nn::{BatchNorm, BatchNormConfig, Dropout, DropoutConfig, Linear, LinearConfig};
use burn::tensor::activation::{leaky_relu, softmax};
use burn::tensor::module::linear;
use burn::tensor::{Device, Int, Tensor};

/// One level of the point pyramid, as index tensors over the batch's flattened rows
/// (`sample · n + point`).
#[derive(Debug, Clone)]
pub struct Level {
    /// Points per sample at this level.
    pub n: usize,
    /// `[B, n, 3]` positions (centred per sample).
    pub xyz: Tensor<3>,
    /// `[B, n, 3]` unit normals (zeros where unknown).
    pub normal: Tensor<3>,
    /// Per neighbourhood the config asks for: flat `[B·n·k]` row indices into this level.
    pub neighbours: Vec<(Neighbourhood, Tensor<1, Int>)>,
    /// Pooling to the next level: flat `[B·n_next·k]` row indices into this level (the
    /// plain K neighbours of the first `n_next` points). `None` on the coarsest level.
    pub pool: Option<Tensor<1, Int>>,
    /// Upsampling from the next level: flat `[B·n]` row indices into the next level (each
    /// point's nearest there). `None` on the coarsest level.
    pub up: Option<Tensor<1, Int>>,
}

impl Level {
    fn neighbourhood(&self, nb: Neighbourhood) -> &Tensor<1, Int> {
        match self.neighbours.iter().find(|(n, _)| *n == nb) {
            Some((_, t)) => t,
            None => panic!("the batch lacks neighbourhood {nb:?}: built for another config"),
        }
    }
}

/// A batch ready for the network.
#[derive(Debug, Clone)]
pub struct NetInput {
    pub batch: usize,
    /// `[B, N, IN_FEATURES]`.
    pub features: Tensor<3>,
    /// `stages + 1` levels, finest first.
    pub levels: Vec<Level>,
    /// `[B, N, HEAD_HIDDEN]` dropout keep mask of the head, already scaled by `1 / (1 − p)`.
    /// Training sets it from its own seeded generator, so that forward passes run at once
    /// on several threads draw the same masks whatever their order; `None` falls back to
    /// burn's dropout (the device's generator). Ignored outside training.
    pub dropout_keep: Option<Tensor<3>>,
}

/// Gather rows of a channels-last tensor by flat index.
///
/// # Shapes
/// - `x`: `[B, n, C]`, `idx`: `[B·m·k]` (rows of the flattened `[B·n, C]`)
/// - output: `[B, m, k, C]`
fn gather(x: Tensor<3>, idx: &Tensor<1, Int>, m: usize, k: usize) -> Tensor<4> {
    let [b, n, c] = x.dims();
    x.reshape([b * n, c]).select(0, idx.clone()).reshape([b, m, k, c])
}

/// Whether `bn` normalises by the batch's own statistics (a training pass), as
/// [`BatchNorm::forward`] decides: else it applies its running statistics, an affine map.
fn bn_trains<const D: usize>(bn: &BatchNorm, x: &Tensor<D>) -> bool {
    x.device().is_autodiff() && bn.training.is_enabled()
}

/// Batch norm with running statistics folded into the linear map before it:
/// `(x·W + b − μ) · s + β` with `s = γ / √(σ² + ε)` is `x·(W·s) + ((b − μ)·s + β)`. One
/// product and one bias instead of the product and four passes over its output.
///
/// # Shapes
/// - `w`: `[d_in, d_out]`, `b`: `[d_out]` → (`[d_in, d_out]`, `[d_out]`)
fn fold_bn(w: Tensor<2>, b: Option<Tensor<1>>, bn: &BatchNorm) -> (Tensor<2>, Tensor<1>) {
    let device = w.device();
    let mean = bn.running_mean.value().to_device(&device);
    let var = bn.running_var.value().to_device(&device);
    let s = bn.gamma.val() / (var + bn.epsilon).sqrt();
    let shift = match b {
        Some(b) => b - mean,
        None => mean.neg(),
    };
    (w * s.clone().unsqueeze_dim::<2>(0), shift * s + bn.beta.val())
}

/// Linear + batch norm + leaky ReLU over the last axis ("shared MLP", a 1×1 convolution).
#[derive(Module, Debug)]
pub struct SharedMlp {
    linear: Linear,
    bn: Option<BatchNorm>,
    act: bool,
    d_out: usize,
}

impl SharedMlp {
    fn new(d_in: usize, d_out: usize, bn: bool, act: bool, device: &Device) -> Self {
        Self {
            linear: LinearConfig::new(d_in, d_out).with_bias(!bn).init(device),
            bn: bn.then(|| BatchNormConfig::new(d_out).init(device)),
            act,
            d_out,
        }
    }

    /// # Shapes
    /// - `x`: `[..., d_in]` → `[..., d_out]`
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        let mut dims = x.dims();
        let c = dims[D - 1];
        let rows = dims[..D - 1].iter().product::<usize>();
        let x = x.reshape([rows, c]);
        let y = match &self.bn {
            Some(bn) if !bn_trains(bn, &x) => {
                let (w, bias) = fold_bn(self.linear.weight.val(), self.linear.bias.as_ref().map(|b| b.val()), bn);
                linear(x, w, Some(bias))
            }
            Some(bn) => bn.forward(self.linear.forward(x)),
            None => self.linear.forward(x),
        };
        dims[D - 1] = self.d_out;
        let y = y.reshape(dims);
        if self.act {
            leaky_relu(y, 0.2)
        } else {
            y
        }
    }
}

/// RCE, the regional coordinate encoder, for one neighbourhood.
///
/// Eq. 4's encoding `MLP(P_i ⊕ P_j ⊕ (P_i − P_j) ⊕ ‖P_i − P_j‖ ⊕ N_i ⊕ w_ij)` starts with
/// a linear map of the concatenation; since `P_j = P_i − (P_i − P_j)`, that map equals
/// `A·[P_i, N_i] + B·[P_i − P_j, ‖·‖, w_ij]` for some A, B. The per-point part is computed
/// once per point and broadcast over the K neighbours (K× less work and no K-fold copies of
/// `P_i` and `N_i`); the function class is exactly eq. 4's.
#[derive(Module, Debug)]
pub struct Rce {
    point: Linear,
    pair: Linear,
    bn: BatchNorm,
    /// DWM's `f`: (distance[, cos angle]) → score.
    dwm: Option<(SharedMlp, SharedMlp)>,
    normals: bool,
    d_out: usize,
}

impl Rce {
    fn new(d_out: usize, normals: bool, dwm: bool, device: &Device) -> Self {
        let g = if normals { 2 } else { 1 };
        Self {
            point: LinearConfig::new(if normals { 6 } else { 3 }, d_out).with_bias(false).init(device),
            pair: LinearConfig::new(4 + usize::from(dwm), d_out).with_bias(false).init(device),
            bn: BatchNormConfig::new(d_out).init(device),
            dwm: dwm.then(|| (SharedMlp::new(g, 8, false, true, device), SharedMlp::new(8, 1, false, false, device))),
            normals,
            d_out,
        }
    }

    /// Encodes each point's neighbourhood, with `w_ij = softmax_j f(‖P_i − P_j‖,
    /// cos∠(N_i, P_j − P_i))` (DWM).
    ///
    /// # Shapes
    /// - `xyz`, `normal`: `[B, n, 3]`; `idx`: `[B·n·k]`
    /// - output: `[B, n, k, d_out]`
    pub fn forward(&self, xyz: &Tensor<3>, normal: &Tensor<3>, idx: &Tensor<1, Int>, k: usize) -> Tensor<4> {
        let [b, n, _] = xyz.dims();
        let pj = gather(xyz.clone(), idx, n, k);
        let diff = xyz.clone().unsqueeze_dim::<4>(2) - pj; // [B,n,k,3], P_i broadcast
        let dist = (diff.clone().powi_scalar(2).sum_dim(3) + 1e-12).sqrt();
        let mut pair = vec![diff.clone(), dist.clone()];
        if let Some((f1, f2)) = &self.dwm {
            let g = if self.normals {
                // cos of the angle between the centre normal and the offset P_j − P_i.
                let ni = normal.clone().unsqueeze_dim::<4>(2);
                let cos = (diff.neg() * ni).sum_dim(3) / (dist.clone() + 1e-6);
                Tensor::cat(vec![dist, cos], 3)
            } else {
                dist
            };
            pair.push(softmax(f2.forward(f1.forward(g)), 2));
        }
        let point_in = if self.normals { Tensor::cat(vec![xyz.clone(), normal.clone()], 2) } else { xyz.clone() };
        let pair = Tensor::cat(pair, 3);
        let h = if bn_trains(&self.bn, &pair) {
            let h = self.pair.forward(pair) + self.point.forward(point_in).unsqueeze_dim::<4>(2);
            self.bn.forward(h.reshape([b * n * k, self.d_out])).reshape([b, n, k, self.d_out])
        } else {
            // Running statistics: the norm folds into both maps, its shift into the
            // per-point part (n rows, not n·k).
            let (wp, shift) = fold_bn(self.pair.weight.val(), None, &self.bn);
            let (wq, _) = fold_bn(self.point.weight.val(), None, &self.bn);
            let point = linear(point_in, wq, Some(shift));
            linear(pair, wp, None) + point.unsqueeze_dim::<4>(2)
        };
        leaky_relu(h, 0.2)
    }
}

/// RandLA-Net's attentive pooling: per-channel softmax scores over the neighbours.
#[derive(Module, Debug)]
pub struct AttPool {
    score: Linear,
    mlp: SharedMlp,
}

impl AttPool {
    fn new(c: usize, d_out: usize, device: &Device) -> Self {
        Self {
            score: LinearConfig::new(c, c).with_bias(false).init(device),
            mlp: SharedMlp::new(c, d_out, true, true, device),
        }
    }

    /// # Shapes
    /// - `f`: `[B, n, k, c]` → `[B, n, d_out]`
    pub fn forward(&self, f: Tensor<4>) -> Tensor<3> {
        let [b, n, _, c] = f.dims();
        let s = softmax(self.score.forward(f.clone()), 2);
        self.mlp.forward((f * s).sum_dim(2).reshape([b, n, c]))
    }
}

/// CAU, the context-aware aggregation unit: H heads each score the K neighbours (local
/// attention within the head), then a softmax across heads weighs each head's summary
/// (global attention), and the weighted heads, concatenated, are projected.
#[derive(Module, Debug)]
pub struct Cau {
    score: Linear,
    value: Linear,
    head_score: Linear,
    mlp: SharedMlp,
    heads: usize,
}

impl Cau {
    fn new(c: usize, d_out: usize, heads: usize, device: &Device) -> Self {
        Self {
            score: LinearConfig::new(c, heads).init(device),
            value: LinearConfig::new(c, c).with_bias(false).init(device),
            head_score: LinearConfig::new(c / heads, 1).init(device),
            mlp: SharedMlp::new(c, d_out, true, true, device),
            heads,
        }
    }

    /// Head `h` summarises the neighbours as `a_h = Σ_j w_jh · (f_j · V_h)`, with `V_h` the
    /// value map's columns of that head. The map is linear, so that is `(Σ_j w_jh f_j) · V_h`:
    /// the neighbours are first weighed (a `[H, k] × [k, c]` product per point), then each
    /// head's sum is projected, once per point instead of once per neighbour (K× fewer
    /// multiply-adds than projecting every neighbour, the same function).
    ///
    /// # Shapes
    /// - `f`: `[B, n, k, c]` (`c` divisible by `heads`) → `[B, n, d_out]`
    pub fn forward(&self, f: Tensor<4>) -> Tensor<3> {
        let [b, n, k, c] = f.dims();
        let h = self.heads;
        // Local: per head, softmax over the K neighbours.
        let w = softmax(self.score.forward(f.clone()), 2).reshape([b * n, k, h]);
        let u = w.swap_dims(1, 2).matmul(f.reshape([b * n, k, c])); // [B·n, H, c]
                                                                    // Each head's sum times that head's value columns: [H, B·n, c] × [H, c, c/H].
        let v = self.value.weight.val().reshape([c, h, c / h]).swap_dims(0, 1);
        let a = u.swap_dims(0, 1).matmul(v).swap_dims(0, 1).reshape([b, n, h, c / h]);
        // Global: softmax across heads (scaled by H so uniform weights keep magnitudes).
        let g = softmax(self.head_score.forward(a.clone()), 2) * (h as f64);
        self.mlp.forward((a * g).reshape([b, n, c]))
    }
}

/// CAU or, when CAU is switched off, attentive pooling.
#[derive(Module, Debug)]
pub struct Aggregate {
    cau: Option<Cau>,
    att: Option<AttPool>,
}

impl Aggregate {
    fn new(c: usize, d_out: usize, cfg: &NetConfig, device: &Device) -> Self {
        if cfg.cau {
            Self { cau: Some(Cau::new(c, d_out, cfg.heads, device)), att: None }
        } else {
            Self { cau: None, att: Some(AttPool::new(c, d_out, device)) }
        }
    }

    /// # Shapes
    /// - `f`: `[B, n, k, c]` → `[B, n, d_out]`
    pub fn forward(&self, f: Tensor<4>) -> Tensor<3> {
        match (&self.cau, &self.att) {
            (Some(cau), _) => cau.forward(f),
            (None, Some(att)) => att.forward(f),
            (None, None) => panic!("Aggregate without a unit"),
        }
    }
}

/// One RCE + aggregation unit over a set of neighbourhoods (MSNS scales, or dilation
/// rates), their outputs fused by a shared MLP when there are several.
#[derive(Module, Debug)]
pub struct Unit {
    rce: Vec<Rce>,
    agg: Vec<Aggregate>,
    fuse: Option<SharedMlp>,
    ks: Vec<usize>,
    dilations: Vec<usize>,
}

impl Unit {
    fn new(nbs: &[Neighbourhood], d_feat: usize, d_out: usize, cfg: &NetConfig, device: &Device) -> Self {
        let rce = nbs.iter().map(|_| Rce::new(d_feat, cfg.normals, cfg.dwm, device)).collect();
        let agg = nbs.iter().map(|_| Aggregate::new(2 * d_feat, d_out, cfg, device)).collect();
        let fuse = (nbs.len() > 1).then(|| SharedMlp::new(d_out * nbs.len(), d_out, true, true, device));
        Self {
            rce,
            agg,
            fuse,
            ks: nbs.iter().map(|n| n.k).collect(),
            dilations: nbs.iter().map(|n| n.dilation).collect(),
        }
    }

    /// # Shapes
    /// - `feat`: `[B, n, d_feat]` (features of the level's points) → `[B, n, d_out]`
    pub fn forward(&self, feat: &Tensor<3>, level: &Level) -> Tensor<3> {
        let n = level.n;
        let outs: Vec<Tensor<3>> = self
            .rce
            .iter()
            .zip(&self.agg)
            .zip(self.ks.iter().zip(&self.dilations))
            .map(|((rce, agg), (&k, &dilation))| {
                let idx = level.neighbourhood(Neighbourhood { k, dilation });
                let enc = rce.forward(&level.xyz, &level.normal, idx, k);
                let neigh = gather(feat.clone(), idx, n, k);
                agg.forward(Tensor::cat(vec![enc, neigh], 3))
            })
            .collect();
        match &self.fuse {
            Some(fuse) => fuse.forward(Tensor::cat(outs, 2)),
            None => outs.into_iter().next().expect("a unit has a neighbourhood"),
        }
    }
}

/// The hierarchical expansion block (TFC): shared MLP → RCE+CAU (MSNS) → RCE+CAU over
/// dilated neighbourhoods → shared MLP, merged with a projected shortcut of the input.
#[derive(Module, Debug)]
pub struct Heb {
    mlp_in: SharedMlp,
    unit1: Unit,
    unit2: Unit,
    mlp_out: SharedMlp,
    shortcut: SharedMlp,
}

impl Heb {
    fn new(d_in: usize, d: usize, cfg: &NetConfig, device: &Device) -> Self {
        let scales: Vec<_> = cfg.rce_scales().into_iter().map(|k| Neighbourhood { k, dilation: 1 }).collect();
        Self {
            mlp_in: SharedMlp::new(d_in, d / 2, true, true, device),
            unit1: Unit::new(&scales, d / 2, d / 2, cfg, device),
            unit2: Unit::new(&cfg.last_neighbourhoods(), d / 2, d, cfg, device),
            mlp_out: SharedMlp::new(d, 2 * d, true, false, device),
            shortcut: SharedMlp::new(d_in, 2 * d, true, false, device),
        }
    }

    /// # Shapes
    /// - `x`: `[B, n, d_in]` → `[B, n, 2·d]`
    pub fn forward(&self, x: Tensor<3>, level: &Level) -> Tensor<3> {
        let f = self.mlp_in.forward(x.clone());
        let f = self.unit1.forward(&f, level);
        let f = self.unit2.forward(&f, level);
        leaky_relu(self.mlp_out.forward(f) + self.shortcut.forward(x), 0.2)
    }
}

/// TJYRoad-Net.
#[derive(Module, Debug)]
pub struct TjyRoadNet {
    fc0: SharedMlp,
    pub encoder: Vec<Heb>,
    dec0: SharedMlp,
    /// Decoder layers 1..=stages, the last nearest the output.
    pub decoder: Vec<SharedMlp>,
    pub head: Head,
    k: usize,
}

/// Width of the head's last hidden layer (where its dropout applies).
pub const HEAD_HIDDEN: usize = 32;

/// 3 FC layers with dropout before the last.
#[derive(Module, Debug)]
pub struct Head {
    fc1: SharedMlp,
    fc2: SharedMlp,
    dropout: Dropout,
    fc3: Linear,
}

impl Head {
    pub fn new(d_in: usize, num_classes: usize, dropout: f64, device: &Device) -> Self {
        Self {
            fc1: SharedMlp::new(d_in, 64, true, true, device),
            fc2: SharedMlp::new(64, HEAD_HIDDEN, true, true, device),
            dropout: DropoutConfig::new(dropout).init(),
            fc3: LinearConfig::new(HEAD_HIDDEN, num_classes).init(device),
        }
    }

    /// The dropout probability before the last layer.
    pub fn dropout_prob(&self) -> f64 {
        self.dropout.prob
    }

    /// `keep`: a dropout mask to use instead of drawing one (see [`NetInput::dropout_keep`]).
    ///
    /// # Shapes
    /// - `x`: `[B, N, d_in]`, `keep`: `[B, N, HEAD_HIDDEN]` → `[B, N, classes]`
    pub fn forward(&self, x: Tensor<3>, keep: Option<&Tensor<3>>) -> Tensor<3> {
        let h = self.fc2.forward(self.fc1.forward(x));
        let h = match keep {
            Some(k) if self.dropout.training.is_enabled() && h.device().is_autodiff() && self.dropout.prob > 0.0 => {
                h * k.clone()
            }
            _ => self.dropout.forward(h),
        };
        self.fc3.forward(h)
    }
}

impl TjyRoadNet {
    /// A freshly initialised network (the device's seed decides the weights).
    ///
    /// # Panics
    /// If `cfg` does not validate (call [`NetConfig::validate`] first).
    pub fn new(cfg: &NetConfig, device: &Device) -> Self {
        if let Err(e) = cfg.validate() {
            panic!("invalid network config: {e}");
        }
        let mut encoder = Vec::new();
        let mut d_in = 8;
        for &d in &cfg.dims {
            encoder.push(Heb::new(d_in, d, cfg, device));
            d_in = 2 * d;
        }
        let last = 2 * cfg.dims[cfg.dims.len() - 1];
        // Skip channels per level: level 0 = stage 0's output, level l ≥ 1 = stage l−1's.
        let skip = |level: usize| 2 * cfg.dims[level.saturating_sub(1)];
        let mut decoder = Vec::new();
        let mut c = last;
        for t in (0..cfg.stages()).rev() {
            decoder.push(SharedMlp::new(skip(t) + c, skip(t), true, true, device));
            c = skip(t);
        }
        Self {
            fc0: SharedMlp::new(IN_FEATURES, 8, true, true, device),
            encoder,
            dec0: SharedMlp::new(last, last, true, true, device),
            decoder,
            head: Head::new(2 * cfg.dims[0], cfg.num_classes, cfg.dropout, device),
            k: cfg.k,
        }
    }

    /// Per-point class scores (logits).
    ///
    /// # Shapes
    /// - `input.features`: `[B, N, IN_FEATURES]`, `input.levels`: `stages + 1`
    /// - output: `[B, N, classes]`
    pub fn forward(&self, input: &NetInput) -> Tensor<3> {
        let levels = &input.levels;
        let mut f = self.fc0.forward(input.features.clone());
        let mut skips = Vec::with_capacity(levels.len());
        for (l, block) in self.encoder.iter().enumerate() {
            let enc = block.forward(f, &levels[l]);
            let pool = levels[l].pool.as_ref().expect("every encoder level pools");
            let pooled = gather(enc.clone(), pool, levels[l + 1].n, self.k).max_dim(2);
            let [b, m, _, c] = pooled.dims();
            if l == 0 {
                skips.push(enc);
            }
            f = pooled.reshape([b, m, c]);
            skips.push(f.clone());
        }
        let mut f = self.dec0.forward(f);
        let stages = self.encoder.len();
        for (j, dec) in self.decoder.iter().enumerate() {
            let t = stages - 1 - j;
            let up = levels[t].up.as_ref().expect("every decoder level upsamples");
            let n = levels[t].n;
            let [b, _, c] = f.dims();
            let interp = gather(f, up, n, 1).reshape([b, n, c]);
            f = dec.forward(Tensor::cat(vec![skips[t].clone(), interp], 2));
        }
        self.head.forward(f, input.dropout_keep.as_ref())
    }
}
