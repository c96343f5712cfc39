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
    /// `[B, n, 3 or 6]` RCE's per-point input: positions (centred per sample), then unit
    /// normals (zeros where unknown) when the config uses normals.
    pub point_in: Tensor<3>,
    /// Per neighbourhood the config asks for.
    pub neighbours: Vec<Neighbours>,
    /// Pooling to the next level: flat `[B·n_next·k]` row indices into this level (the
    /// plain K neighbours of the first `n_next` points). `None` on the coarsest level.
    pub pool: Option<Tensor<1, Int>>,
    /// Upsampling from the next level: flat `[B·n]` row indices into the next level (each
    /// point's nearest there). `None` on the coarsest level.
    pub up: Option<Tensor<1, Int>>,
}

/// One neighbourhood of a level: who the neighbours are and, for the neighbourhoods RCE
/// encodes, the geometry of each pair. The geometry depends on the data only, so the data
/// side computes it in one pass (no gradient flows into positions).
#[derive(Debug, Clone)]
pub struct Neighbours {
    pub nb: Neighbourhood,
    /// Flat `[B·n·k]` row indices into this level.
    pub idx: Tensor<1, Int>,
    /// `[B·n·k, 4]`: `P_i − P_j` and `‖P_i − P_j‖`; `None` where no RCE uses this
    /// neighbourhood (the pooling's plain K).
    pub offsets: Option<Tensor<2>>,
    /// `[B·n·k, 1 or 2]`, DWM's input: `‖P_i − P_j‖`, then `cos∠(N_i, P_j − P_i)` with
    /// normals; `None` without DWM.
    pub dwm_in: Option<Tensor<2>>,
}

impl Level {
    fn neighbourhood(&self, nb: Neighbourhood) -> &Neighbours {
        match self.neighbours.iter().find(|n| n.nb == nb) {
            Some(t) => t,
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

/// `x · w + b` over the last axis as one 2-D product. burn's `linear` keeps an input of
/// shape `[.., k, c]` whose `k` fills its row tiles (a neighbourhood of 16) as a batch of
/// `[k, c]` products, one per point: many small products instead of one large one.
///
/// # Shapes
/// - `x`: `[..., d_in]`, `w`: `[d_in, d_out]`, `b`: `[d_out]` → `[..., d_out]`
fn linear_rows<const D: usize>(x: Tensor<D>, w: Tensor<2>, b: Option<Tensor<1>>) -> Tensor<D> {
    let mut dims = x.dims();
    let c = dims[D - 1];
    let rows = dims[..D - 1].iter().product::<usize>();
    dims[D - 1] = w.dims()[1];
    linear(x.reshape([rows, c]), w, b).reshape(dims)
}

/// [`linear_rows`] with a [`Linear`]'s weights.
fn apply<const D: usize>(l: &Linear, x: Tensor<D>) -> Tensor<D> {
    linear_rows(x, l.weight.val(), l.bias.as_ref().map(|b| b.val()))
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
pub(crate) fn fold_bn(w: Tensor<2>, b: Option<Tensor<1>>, bn: &BatchNorm) -> (Tensor<2>, Tensor<1>) {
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
    pub(crate) linear: Linear,
    pub(crate) bn: Option<BatchNorm>,
    pub(crate) act: bool,
    pub(crate) d_out: usize,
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
        self.forward_parts(vec![x])
    }

    /// The layer applied to the concatenation of `parts` along the last axis, without
    /// concatenating: each part through its rows of the weights, the products summed.
    ///
    /// # Shapes
    /// - `parts`: `[..., d_i]` each, `Σ d_i = d_in` → `[..., d_out]`
    ///
    /// # Panics
    /// If `parts` is empty.
    pub fn forward_parts<const D: usize>(&self, parts: Vec<Tensor<D>>) -> Tensor<D> {
        let Some(first) = parts.first() else { panic!("a shared MLP needs an input") };
        let mut dims = first.dims();
        let rows = dims[..D - 1].iter().product::<usize>();
        let (w, bias) = (self.linear.weight.val(), self.linear.bias.as_ref().map(|b| b.val()));
        let trains = self.bn.as_ref().is_some_and(|bn| bn_trains(bn, first));
        let (w, bias) = match &self.bn {
            Some(bn) if !trains => {
                let (w, b) = fold_bn(w, bias, bn);
                (w, Some(b))
            }
            _ => (w, bias),
        };
        let single = parts.len() == 1;
        let (mut bias, mut start) = (bias, 0);
        let mut y = parts
            .into_iter()
            .map(|x| {
                let c = x.dims()[D - 1];
                let wx = if single { w.clone() } else { w.clone().slice([start..start + c]) };
                start += c;
                linear(x.reshape([rows, c]), wx, bias.take())
            })
            .reduce(|a, b| a + b)
            .unwrap_or_else(|| panic!("a shared MLP needs an input"));
        if trains {
            if let Some(bn) = &self.bn {
                y = bn.forward(y);
            }
        }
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
    pub(crate) point: Linear,
    pub(crate) pair: Linear,
    pub(crate) bn: BatchNorm,
    /// DWM's `f`: (distance[, cos angle]) → score.
    pub(crate) dwm: Option<(SharedMlp, SharedMlp)>,
    pub(crate) normals: bool,
    pub(crate) d_out: usize,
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
    /// cos∠(N_i, P_j − P_i))` (DWM). The pair map's input `[P_i − P_j, ‖·‖, w_ij]` is never
    /// concatenated: its first four columns come ready from the data side, and `w_ij`'s
    /// row of the map is added as an outer product.
    ///
    /// # Shapes
    /// - `point_in`: `[B, n, 3 or 6]`; `nbh`'s tensors: `[B·n·k, ..]`
    /// - output: `[B, n, k, d_out]`
    ///
    /// # Panics
    /// If the batch was built for another config (no pair geometry, or no DWM input where
    /// this unit has DWM).
    pub fn forward(&self, point_in: &Tensor<3>, nbh: &Neighbours, k: usize) -> Tensor<4> {
        let [b, n, _] = point_in.dims();
        let (rows, d) = (b * n * k, self.d_out);
        let offsets = nbh.offsets.clone().unwrap_or_else(|| panic!("no pair geometry for {:?}", nbh.nb));
        let w = self.dwm.as_ref().map(|(f1, f2)| {
            let g = nbh.dwm_in.clone().unwrap_or_else(|| panic!("no DWM input for {:?}", nbh.nb));
            // Softmax over each point's k neighbours.
            softmax(f2.forward(f1.forward(g)).reshape([b * n, k]), 1).reshape([rows, 1])
        });
        let trains = bn_trains(&self.bn, point_in);
        let (wp, wq, shift) = if trains {
            (self.pair.weight.val(), self.point.weight.val(), None)
        } else {
            // Running statistics: the norm folds into both maps, its shift into the
            // per-point part (n rows, not n·k).
            let (wp, shift) = fold_bn(self.pair.weight.val(), None, &self.bn);
            let (wq, _) = fold_bn(self.point.weight.val(), None, &self.bn);
            (wp, wq, Some(shift))
        };
        let mut h = offsets.matmul(wp.clone().slice([0..4]));
        if let Some(w) = w {
            h = h + w * wp.slice([4..5]);
        }
        let point = linear_rows(point_in.clone(), wq, shift);
        let h = h.reshape([b, n, k, d]) + point.unsqueeze_dim::<4>(2);
        let h = if trains { self.bn.forward(h.reshape([rows, d])).reshape([b, n, k, d]) } else { h };
        leaky_relu(h, 0.2)
    }
}

/// RandLA-Net's attentive pooling: per-channel softmax scores over the neighbours.
#[derive(Module, Debug)]
pub struct AttPool {
    pub(crate) score: Linear,
    pub(crate) mlp: SharedMlp,
}

impl AttPool {
    fn new(c: usize, d_out: usize, device: &Device) -> Self {
        Self {
            score: LinearConfig::new(c, c).with_bias(false).init(device),
            mlp: SharedMlp::new(c, d_out, true, true, device),
        }
    }

    /// # Shapes
    /// - `enc`: `[B, n, k, c_e]`, `neigh`: `[B, n, k, c − c_e]` → `[B, n, d_out]`
    pub fn forward(&self, enc: Tensor<4>, neigh: Tensor<4>) -> Tensor<3> {
        let f = Tensor::cat(vec![enc, neigh], 3);
        let [b, n, _, c] = f.dims();
        let s = softmax(apply(&self.score, f.clone()), 2);
        self.mlp.forward((f * s).sum_dim(2).reshape([b, n, c]))
    }
}

/// CAU, the context-aware aggregation unit: H heads each score the K neighbours (local
/// attention within the head), then a softmax across heads weighs each head's summary
/// (global attention), and the weighted heads, concatenated, are projected.
#[derive(Module, Debug)]
pub struct Cau {
    pub(crate) score: Linear,
    pub(crate) value: Linear,
    pub(crate) head_score: Linear,
    pub(crate) mlp: SharedMlp,
    pub(crate) heads: usize,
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
    /// multiply-adds than projecting every neighbour, the same function). The input
    /// `f_j = [enc_j, neigh_j]` is taken in its two parts, each through its rows of the
    /// maps, so it is never concatenated.
    ///
    /// # Shapes
    /// - `enc`: `[B, n, k, c_e]`, `neigh`: `[B, n, k, c − c_e]` (`c` divisible by `heads`)
    /// - output: `[B, n, d_out]`
    pub fn forward(&self, enc: Tensor<4>, neigh: Tensor<4>) -> Tensor<3> {
        let [b, n, k, ce] = enc.dims();
        let c = ce + neigh.dims()[3];
        let h = self.heads;
        // Local: per head, softmax over the K neighbours.
        let ws = self.score.weight.val();
        let score = linear_rows(enc.clone(), ws.clone().slice([0..ce]), self.score.bias.as_ref().map(|b| b.val()))
            + linear_rows(neigh.clone(), ws.slice([ce..c]), None);
        // [B·n, H, k]
        let w = softmax(score.reshape([b * n, k, h]).swap_dims(1, 2), 2);
        // Each head's weighed sum times that head's value columns: [H, B·n, c_x] × [H, c_x, c/H].
        let v = self.value.weight.val().reshape([c, h, c / h]).swap_dims(0, 1);
        let part = |x: Tensor<4>, cols: std::ops::Range<usize>| {
            let u = w.clone().matmul(x.reshape([b * n, k, cols.len()])); // [B·n, H, c_x]
            u.swap_dims(0, 1).matmul(v.clone().slice([0..h, cols, 0..c / h]))
        };
        let a = part(enc, 0..ce) + part(neigh, ce..c);
        let a = a.swap_dims(0, 1).reshape([b, n, h, c / h]);
        // Global: softmax across heads (scaled by H so uniform weights keep magnitudes).
        let g = softmax(apply(&self.head_score, a.clone()), 2) * (h as f64);
        self.mlp.forward((a * g).reshape([b, n, c]))
    }
}

/// CAU or, when CAU is switched off, attentive pooling.
#[derive(Module, Debug)]
pub struct Aggregate {
    pub(crate) cau: Option<Cau>,
    pub(crate) att: Option<AttPool>,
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
    /// - `enc`: `[B, n, k, c_e]`, `neigh`: `[B, n, k, c − c_e]` → `[B, n, d_out]`
    pub fn forward(&self, enc: Tensor<4>, neigh: Tensor<4>) -> Tensor<3> {
        match (&self.cau, &self.att) {
            (Some(cau), _) => cau.forward(enc, neigh),
            (None, Some(att)) => att.forward(enc, neigh),
            (None, None) => panic!("Aggregate without a unit"),
        }
    }
}

/// One RCE + aggregation unit over a set of neighbourhoods (MSNS scales, or dilation
/// rates), their outputs fused by a shared MLP when there are several.
#[derive(Module, Debug)]
pub struct Unit {
    pub(crate) rce: Vec<Rce>,
    pub(crate) agg: Vec<Aggregate>,
    pub(crate) fuse: Option<SharedMlp>,
    pub(crate) ks: Vec<usize>,
    pub(crate) dilations: Vec<usize>,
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
                let nbh = level.neighbourhood(Neighbourhood { k, dilation });
                let enc = rce.forward(&level.point_in, nbh, k);
                let neigh = gather(feat.clone(), &nbh.idx, n, k);
                agg.forward(enc, neigh)
            })
            .collect();
        match &self.fuse {
            Some(fuse) => fuse.forward_parts(outs),
            None => outs.into_iter().next().expect("a unit has a neighbourhood"),
        }
    }
}

/// The hierarchical expansion block (TFC): shared MLP → RCE+CAU (MSNS) → RCE+CAU over
/// dilated neighbourhoods → shared MLP, merged with a projected shortcut of the input.
#[derive(Module, Debug)]
pub struct Heb {
    pub(crate) mlp_in: SharedMlp,
    pub(crate) unit1: Unit,
    pub(crate) unit2: Unit,
    pub(crate) mlp_out: SharedMlp,
    pub(crate) shortcut: SharedMlp,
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
    pub(crate) fc0: SharedMlp,
    pub encoder: Vec<Heb>,
    pub(crate) dec0: SharedMlp,
    /// Decoder layers 1..=stages, the last nearest the output.
    pub decoder: Vec<SharedMlp>,
    pub head: Head,
    pub(crate) k: usize,
}

/// Width of the head's last hidden layer (where its dropout applies).
pub const HEAD_HIDDEN: usize = 32;

/// 3 FC layers with dropout before the last.
#[derive(Module, Debug)]
pub struct Head {
    pub(crate) fc1: SharedMlp,
    pub(crate) fc2: SharedMlp,
    pub(crate) dropout: Dropout,
    pub(crate) fc3: Linear,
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
        apply(&self.fc3, h)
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
            f = dec.forward_parts(vec![skips[t].clone(), interp]);
        }
        self.head.forward(f, input.dropout_keep.as_ref())
    }
}

#[cfg(test)]
mod tests {
    //! The reorganised layers against the textbook form of the same functions: concatenate
    //! the inputs, apply every map to every neighbour, normalise after the product.

    use super::*;
    use crate::data::{collate, pyramid, Sample};
    use burn::module::{Param, RunningState};
    use burn::tensor::Distribution;

    fn rand<const D: usize>(shape: [usize; D], device: &Device) -> Tensor<D> {
        Tensor::random(shape, Distribution::Normal(0.0, 1.0), device)
    }

    fn max_diff<const D: usize>(a: Tensor<D>, b: Tensor<D>) -> f32 {
        (a - b).abs().max().into_scalar()
    }

    /// Running statistics and affine parameters away from their initial 0/1.
    fn perturb(bn: &mut BatchNorm, device: &Device) {
        let [c] = bn.gamma.val().dims();
        bn.running_mean = RunningState::new(rand([c], device));
        bn.running_var = RunningState::new(rand([c], device).abs() + 0.5);
        bn.gamma = Param::from_tensor(rand([c], device));
        bn.beta = Param::from_tensor(rand([c], device));
    }

    /// A crop of `n` scattered points with unit normals, its pyramid built for `cfg`.
    fn sample(n: usize, cfg: &NetConfig, seed: u64) -> Sample {
        let mut next = crate::test_util::uniform(seed);
        let xyz: Vec<[f32; 3]> = (0..n).map(|_| [4.0 * next(), 4.0 * next(), next()]).collect();
        let normals = (0..n)
            .map(|_| {
                let v = [next(), next(), next() + 1.0];
                let l = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
                v.map(|c| c / l)
            })
            .collect();
        let levels = pyramid(&xyz, cfg);
        Sample {
            points: (0..n as u32).collect(),
            features: vec![[0.0; IN_FEATURES]; n],
            xyz,
            normals,
            labels: vec![0; n],
            levels,
        }
    }

    #[test]
    fn cau_equals_projecting_every_neighbour() {
        let device = Device::flex();
        let mut cau = Cau::new(16, 12, 4, &device);
        if let Some(bn) = &mut cau.mlp.bn {
            perturb(bn, &device);
        }
        let (enc, neigh) = (rand([2, 5, 6, 8], &device), rand([2, 5, 6, 8], &device));
        let f = Tensor::cat(vec![enc.clone(), neigh.clone()], 3);
        let w = softmax(cau.score.forward(f.clone()), 2).unsqueeze_dim::<5>(4);
        let v = cau.value.forward(f).reshape([2, 5, 6, 4, 4]);
        let a = (v * w).sum_dim(2).reshape([2, 5, 4, 4]);
        let g = softmax(cau.head_score.forward(a.clone()), 2) * 4.0;
        let want = cau.mlp.forward((a * g).reshape([2, 5, 16]));
        assert!(max_diff(cau.forward(enc, neigh), want) < 1e-4);
    }

    #[test]
    fn folded_batch_norm_and_split_inputs_equal_the_layers() {
        let device = Device::flex();
        let mut mlp = SharedMlp::new(10, 7, true, true, &device);
        if let Some(bn) = &mut mlp.bn {
            perturb(bn, &device);
        }
        let (x1, x2) = (rand([3, 9, 4], &device), rand([3, 9, 6], &device));
        let x = Tensor::cat(vec![x1.clone(), x2.clone()], 2);
        let bn = mlp.bn.as_ref().unwrap();
        let want = leaky_relu(bn.forward(mlp.linear.forward(x.clone().reshape([27, 10]))).reshape([3, 9, 7]), 0.2);
        assert!(max_diff(mlp.forward_parts(vec![x1, x2]), want.clone()) < 1e-4);
        assert!(max_diff(mlp.forward(x), want) < 1e-4);
    }

    #[test]
    fn rce_equals_eq4_from_the_positions() {
        let device = Device::flex();
        let cfg = NetConfig::laser(7);
        let samples = [sample(200, &cfg, 1), sample(200, &cfg, 2)];
        let input = collate(&samples, &cfg, &device);
        let level = &input.levels[0];
        let (b, n) = (2, 200);
        for nb in cfg.rce_neighbourhoods() {
            let k = nb.k;
            let nbh = level.neighbourhood(nb);
            let mut rce = Rce::new(8, true, true, &device);
            perturb(&mut rce.bn, &device);
            // Eq. 4 from the positions and normals, as the network computed it before the
            // data side supplied the pair geometry.
            let xyz = level.point_in.clone().slice([0..b, 0..n, 0..3]);
            let normal = level.point_in.clone().slice([0..b, 0..n, 3..6]);
            let diff = xyz.clone().unsqueeze_dim::<4>(2) - gather(xyz, &nbh.idx, n, k);
            let dist = (diff.clone().powi_scalar(2).sum_dim(3) + 1e-12).sqrt();
            let cos = (diff.clone().neg() * normal.unsqueeze_dim::<4>(2)).sum_dim(3) / (dist.clone() + 1e-6);
            let (f1, f2) = rce.dwm.as_ref().unwrap();
            let w = softmax(f2.forward(f1.forward(Tensor::cat(vec![dist.clone(), cos], 3))), 2);
            let h = rce.pair.forward(Tensor::cat(vec![diff, dist, w], 3))
                + rce.point.forward(level.point_in.clone()).unsqueeze_dim::<4>(2);
            let want = leaky_relu(rce.bn.forward(h.reshape([b * n * k, 8])).reshape([b, n, k, 8]), 0.2);
            let got = rce.forward(&level.point_in, nbh, k);
            assert!(max_diff(got, want) < 1e-4, "{nb:?}");
        }
    }
}
