//! Fused CPU inference: the trained network's forward pass on one crop, without tensors.
//!
//! The burn forward pass ([`TjyRoadNet::forward`]) materialises every pair tensor
//! (`[n, k, c]` per neighbourhood), and most of its time goes to writing and reading
//! them. Inference needs no gradient, so this engine computes the same function point by
//! point, with each point's neighbourhood held in a few kilobytes:
//!
//! - batch norm is folded into the linear map before it (as the burn path does);
//! - every map that is linear in a neighbour's *features* is applied once per point and
//!   gathered, not once per pair: CAU's scores and values of `neigh_j` are
//!   `(g · W)[j]`, so only the encoding `enc_ij` (which depends on the pair's geometry) is
//!   computed per pair;
//! - CAU's heads sum their weighed encodings first and project the sums once per point
//!   (`(Σ_j w_jh enc_ij) · V_h`), as the burn path does;
//! - CAU's pair loops run eight points at a time, one per vector lane (`cau_lanes`), so
//!   the narrow first stage fills whole vectors;
//! - the per-point loops are compiled twice, for AVX2 + FMA and for the baseline
//!   instruction set, and the CPU picks at run time; products over all points of a level
//!   go to `gemm` (the crate burn-flex uses);
//! - softmax uses [`exp`], a polynomial `e^x` that vectorises (relative error ≤ 2·10⁻⁷).
//!
//! The same weights give the burn path's logits to float rounding (the tests compare the
//! two on every variant); the crops, votes and decisions around it are unchanged.

use crate::config::{Neighbourhood, NetConfig, IN_FEATURES};
use crate::data::{Sample, SampleLevel};
use crate::model::{fold_bn, Aggregate, Heb, Rce, SharedMlp, TjyRoadNet, Unit};
use burn::nn::Linear;
use burn::tensor::Tensor;

/// Leaky ReLU slope of every activation in the network.
const SLOPE: f32 = 0.2;

/// The values of a weight tensor, row-major.
fn values<const D: usize>(t: Tensor<D>) -> Result<Vec<f32>, String> {
    t.into_data().convert::<f32>().try_into_vec::<f32>().map_err(|e| format!("weights not readable as f32: {e:?}"))
}

/// `dst[m × n] (+)= a[m × k] · b[k × n]`, each row-major with its own row stride.
///
/// # Panics
/// If a slice is too short for its shape and stride (a bug in the caller).
#[allow(clippy::too_many_arguments)]
fn matmul(
    dst: &mut [f32],
    dst_rs: usize,
    a: &[f32],
    a_rs: usize,
    b: &[f32],
    b_rs: usize,
    m: usize,
    k: usize,
    n: usize,
    acc: bool,
) {
    if m == 0 || n == 0 {
        return;
    }
    let need = |rows: usize, rs: usize, cols: usize| (rows - 1) * rs + cols;
    assert!(dst.len() >= need(m, dst_rs, n), "matmul: destination too short");
    if k == 0 {
        if !acc {
            for r in 0..m {
                dst[r * dst_rs..r * dst_rs + n].fill(0.0);
            }
        }
        return;
    }
    assert!(a.len() >= need(m, a_rs, k) && b.len() >= need(k, b_rs, n), "matmul: operand too short");
    // SAFETY: the asserts above keep every element gemm reads or writes inside the three
    // slices (row strides as given, column stride 1); `dst` is borrowed mutably, so it
    // aliases neither operand.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            dst_rs as isize,
            acc,
            a.as_ptr(),
            1,
            a_rs as isize,
            b.as_ptr(),
            1,
            b_rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// Compiles `$body` for AVX2 + FMA and for the baseline instruction set, and runs the
/// best one the CPU has. Functions the body calls should be `#[inline(always)]`, so that
/// they are compiled into each version.
macro_rules! multiversion {
    ($(#[$m:meta])* fn $name:ident($($arg:ident : $ty:ty),* $(,)?) $body:block) => {
        $(#[$m])*
        #[allow(clippy::too_many_arguments)]
        fn $name($($arg: $ty),*) {
            #[inline(always)]
            #[allow(clippy::too_many_arguments)]
            fn imp($($arg: $ty),*) $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2,fma")]
                #[allow(clippy::too_many_arguments)]
                fn avx2($($arg: $ty),*) {
                    imp($($arg),*)
                }
                if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                    // SAFETY: the CPU has AVX2 and FMA, checked just above.
                    return unsafe { avx2($($arg),*) };
                }
            }
            imp($($arg),*)
        }
    };
}

/// `e^x` for `x ≤ 88`: `2^n · p(r)` with `n = round(x / ln 2)` and a degree-6 Taylor
/// polynomial on `|r| ≤ ln 2 / 2` (relative error ≤ 2·10⁻⁷); 0 below −87. Plain float and
/// integer arithmetic, so loops over it vectorise.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    // 1.5 · 2²³: adding and subtracting it rounds to the nearest integer.
    const ROUND: f32 = 12_582_912.0;
    let under = x < -87.0;
    let x = x.clamp(-87.0, 88.0);
    let t = x * LOG2E + ROUND;
    let n = t - ROUND;
    let r = x - n * LN2_HI - n * LN2_LO;
    let p = 1.0 + r * (1.0 + r * (0.5 + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    // `t` lies in [2²³, 2²⁴), where its bits count in units of 1: they hold `n` over
    // ROUND's bits (no float-to-integer conversion, which does not vectorise cheaply).
    let scale = f32::from_bits(t.to_bits().wrapping_sub(ROUND.to_bits()).wrapping_add(127) << 23);
    if under {
        0.0
    } else {
        p * scale
    }
}

#[inline(always)]
fn leaky(v: f32) -> f32 {
    if v > 0.0 {
        v
    } else {
        SLOPE * v
    }
}

/// `y += a · x`.
#[inline(always)]
fn axpy(y: &mut [f32], a: f32, x: &[f32]) {
    for (y, x) in y.iter_mut().zip(x) {
        *y += a * x;
    }
}

multiversion! {
    /// `x[r] = act(x[r] + b)` for every row `r` of `x` (`b.len()` columns).
    fn bias_act(x: &mut [f32], b: &[f32], act: bool) {
        for row in x.chunks_exact_mut(b.len().max(1)) {
            for (v, b) in row.iter_mut().zip(b) {
                let s = *v + b;
                *v = if act { leaky(s) } else { s };
            }
        }
    }
}

multiversion! {
    /// In place, a softmax of each row of `x` (`c` columns).
    fn softmax_rows(x: &mut [f32], c: usize) {
        for row in x.chunks_exact_mut(c.max(1)) {
            softmax_in_place(row);
        }
    }
}

/// `act(x · W + b)`, batch norm folded into `W` and `b` (a shared MLP at inference).
#[derive(Debug, Clone)]
struct Dense {
    /// `[d_in, d_out]`.
    w: Vec<f32>,
    b: Vec<f32>,
    d_in: usize,
    d_out: usize,
    act: bool,
}

impl Dense {
    fn from_mlp(m: &SharedMlp) -> Result<Self, String> {
        let (w, b) = (m.linear.weight.val(), m.linear.bias.as_ref().map(|b| b.val()));
        let [d_in, d_out] = w.dims();
        let (w, b) = match &m.bn {
            Some(bn) => {
                let (w, b) = fold_bn(w, b, bn);
                (w, Some(b))
            }
            None => (w, b),
        };
        let b = match b {
            Some(b) => values(b)?,
            None => vec![0.0; d_out],
        };
        Ok(Self { w: values(w)?, b, d_in, d_out, act: m.act })
    }

    fn from_linear(l: &Linear) -> Result<Self, String> {
        let w = l.weight.val();
        let [d_in, d_out] = w.dims();
        let b = match &l.bias {
            Some(b) => values(b.val())?,
            None => vec![0.0; d_out],
        };
        Ok(Self { w: values(w)?, b, d_in, d_out, act: false })
    }

    /// The layer applied to the concatenation of `parts` (each `rows × width`, widths
    /// summing to `d_in`) without concatenating.
    ///
    /// # Shapes
    /// - `parts`: `[rows, d_i]` each, `Σ d_i = d_in` → `[rows, d_out]`
    fn forward_parts(&self, parts: &[(&[f32], usize)], rows: usize) -> Vec<f32> {
        let mut y = vec![0f32; rows * self.d_out];
        let mut start = 0;
        for (i, &(x, c)) in parts.iter().enumerate() {
            let w = &self.w[start * self.d_out..(start + c) * self.d_out];
            matmul(&mut y, self.d_out, x, c, w, self.d_out, rows, c, self.d_out, i > 0);
            start += c;
        }
        debug_assert_eq!(start, self.d_in, "parts do not add up to the layer's input");
        bias_act(&mut y, &self.b, self.act);
        y
    }

    /// # Shapes
    /// - `x`: `[rows, d_in]` → `[rows, d_out]`
    fn forward(&self, x: &[f32], rows: usize) -> Vec<f32> {
        self.forward_parts(&[(x, self.d_in)], rows)
    }
}

/// DWM's `f`: (distance[, cos angle]) → 8 → score.
#[derive(Debug, Clone)]
struct Dwm {
    /// `[g, 8]` (`g` = 2 with normals, else 1) and its bias.
    w1: Vec<f32>,
    b1: Vec<f32>,
    /// `[8]` and its bias.
    w2: Vec<f32>,
    b2: f32,
}

/// RCE's folded maps: `enc_ij = leaky([P_i, N_i]·Wq + shift + [P_i − P_j, ‖·‖, w_ij]·Wp)`.
#[derive(Debug, Clone)]
struct RceW {
    /// `[3 or 6, ce]`.
    wq: Vec<f32>,
    shift: Vec<f32>,
    /// `[4 or 5, ce]`: offset x, y, z, distance, then DWM's weight.
    wp: Vec<f32>,
    dwm: Option<Dwm>,
    normals: bool,
    ce: usize,
}

impl RceW {
    fn new(r: &Rce) -> Result<Self, String> {
        let (wp, shift) = fold_bn(r.pair.weight.val(), None, &r.bn);
        let (wq, _) = fold_bn(r.point.weight.val(), None, &r.bn);
        let dwm = match &r.dwm {
            Some((f1, f2)) => {
                let (f1, f2) = (Dense::from_mlp(f1)?, Dense::from_mlp(f2)?);
                if f1.d_out != 8 || f2.d_in != 8 || f2.d_out != 1 || !f1.act || f2.act {
                    return Err("DWM's layers are not the 8-wide pair the engine knows".into());
                }
                Some(Dwm { w1: f1.w, b1: f1.b, w2: f2.w, b2: f2.b[0] })
            }
            None => None,
        };
        Ok(Self { wq: values(wq)?, shift: values(shift)?, wp: values(wp)?, dwm, normals: r.normals, ce: r.d_out })
    }
}

/// The aggregation after RCE, with the weights of its feature part split off.
#[derive(Debug, Clone)]
enum AggW {
    /// CAU: scores `[c, H]` + bias, values `[c, c]`, head scores `[c/H]` + bias, MLP.
    Cau { ws: Vec<f32>, bs: Vec<f32>, v: Vec<f32>, hs: Vec<f32>, hb: f32, heads: usize, mlp: Dense },
    /// Attentive pooling: scores `[c, c]`, MLP.
    Att { ws: Vec<f32>, mlp: Dense },
}

impl AggW {
    fn new(a: &Aggregate) -> Result<Self, String> {
        match (&a.cau, &a.att) {
            (Some(c), _) => {
                let hsc = Dense::from_linear(&c.head_score)?;
                Ok(Self::Cau {
                    ws: values(c.score.weight.val())?,
                    bs: Dense::from_linear(&c.score)?.b,
                    v: values(c.value.weight.val())?,
                    hs: hsc.w,
                    hb: hsc.b[0],
                    heads: c.heads,
                    mlp: Dense::from_mlp(&c.mlp)?,
                })
            }
            (None, Some(p)) => Ok(Self::Att { ws: values(p.score.weight.val())?, mlp: Dense::from_mlp(&p.mlp)? }),
            (None, None) => Err("an aggregation without a unit".into()),
        }
    }
}

#[derive(Debug, Clone)]
struct UnitW {
    branches: Vec<(RceW, AggW, Neighbourhood)>,
    fuse: Option<Dense>,
}

impl UnitW {
    fn new(u: &Unit) -> Result<Self, String> {
        let branches = u
            .rce
            .iter()
            .zip(&u.agg)
            .zip(u.ks.iter().zip(&u.dilations))
            .map(|((r, a), (&k, &dilation))| {
                let (r, a) = (RceW::new(r)?, AggW::new(a)?);
                if let AggW::Cau { ws, heads, .. } = &a {
                    // `ws` is [c, H]: a head sums c / H columns.
                    let ch = ws.len() / heads / heads;
                    if r.ce > MAX_ROW || ch > MAX_ROW {
                        return Err(format!(
                            "CAU rows of {} and {ch}: the engine sums rows of at most {MAX_ROW}",
                            r.ce
                        ));
                    }
                }
                Ok((r, a, Neighbourhood { k, dilation }))
            })
            .collect::<Result<_, String>>()?;
        Ok(Self { branches, fuse: u.fuse.as_ref().map(Dense::from_mlp).transpose()? })
    }
}

#[derive(Debug, Clone)]
struct HebW {
    mlp_in: Dense,
    unit1: UnitW,
    unit2: UnitW,
    mlp_out: Dense,
    shortcut: Dense,
}

impl HebW {
    fn new(h: &Heb) -> Result<Self, String> {
        Ok(Self {
            mlp_in: Dense::from_mlp(&h.mlp_in)?,
            unit1: UnitW::new(&h.unit1)?,
            unit2: UnitW::new(&h.unit2)?,
            mlp_out: Dense::from_mlp(&h.mlp_out)?,
            shortcut: Dense::from_mlp(&h.shortcut)?,
        })
    }
}

/// A level of one crop: its points (a prefix of the crop's) and neighbour table.
struct Geo<'a> {
    xyz: &'a [[f32; 3]],
    normals: &'a [[f32; 3]],
    lv: &'a SampleLevel,
    n: usize,
}

/// The network's weights, read out of a [`TjyRoadNet`] for fused inference.
#[derive(Debug, Clone)]
pub struct Engine {
    fc0: Dense,
    encoder: Vec<HebW>,
    dec0: Dense,
    decoder: Vec<Dense>,
    head: [Dense; 3],
    k: usize,
    normals: bool,
    classes: usize,
}

impl Engine {
    /// Reads the weights of `model` (built for `cfg`).
    ///
    /// # Errors
    /// A message when a layer does not have the shape `cfg` says, or weights are not f32.
    pub fn new(model: &TjyRoadNet, cfg: &NetConfig) -> Result<Self, String> {
        let head = [
            Dense::from_mlp(&model.head.fc1)?,
            Dense::from_mlp(&model.head.fc2)?,
            Dense::from_linear(&model.head.fc3)?,
        ];
        if head[2].d_out != cfg.num_classes {
            return Err(format!("the head has {} classes, the config {}", head[2].d_out, cfg.num_classes));
        }
        let fc0 = Dense::from_mlp(&model.fc0)?;
        if fc0.d_in != IN_FEATURES {
            return Err(format!("the first layer takes {} features, not {IN_FEATURES}", fc0.d_in));
        }
        if model.encoder.len() != cfg.stages() || model.decoder.len() != cfg.stages() {
            return Err(format!("the network has {} encoder stages, the config {}", model.encoder.len(), cfg.stages()));
        }
        Ok(Self {
            fc0,
            encoder: model.encoder.iter().map(HebW::new).collect::<Result<_, _>>()?,
            dec0: Dense::from_mlp(&model.dec0)?,
            decoder: model.decoder.iter().map(Dense::from_mlp).collect::<Result<_, _>>()?,
            head,
            k: model.k,
            normals: cfg.normals,
            classes: cfg.num_classes,
        })
    }

    /// Per-point class scores (logits) of one crop, in the crop's (pyramid) order; the
    /// same function as [`TjyRoadNet::forward`] in inference mode.
    ///
    /// # Shapes
    /// - `s`: a crop of `n` points with its pyramid → `[n, classes]`, row-major
    ///
    /// # Panics
    /// If the crop's pyramid was built for another config (fewer levels or a narrower
    /// neighbour table than the network gathers over).
    pub fn logits(&self, s: &Sample) -> Vec<f32> {
        let stages = self.encoder.len();
        assert!(s.levels.len() > stages, "the crop has {} levels for {stages} stages", s.levels.len());
        let geo = |l: usize| Geo { xyz: &s.xyz, normals: &s.normals, lv: &s.levels[l], n: s.levels[l].n };
        let n0 = s.levels[0].n;
        let input = self.fc0.forward(s.features.as_flattened(), n0);
        // Stage 0's output, then each stage's pooled output (the next stage's input).
        let mut skips: Vec<(Vec<f32>, usize)> = Vec::with_capacity(stages + 1);
        let plain = Neighbourhood { k: self.k, dilation: 1 };
        for (l, block) in self.encoder.iter().enumerate() {
            let g = geo(l);
            let x = if l == 0 { &input } else { &skips[skips.len() - 1].0 };
            let enc = self.heb(block, x, &g);
            let c = block.mlp_out.d_out;
            let m = s.levels[l + 1].n;
            let mut pooled = vec![f32::NEG_INFINITY; m * c];
            pool_max(&mut pooled, &enc, c, g.lv, plain, m);
            if l == 0 {
                skips.push((enc, c));
            }
            skips.push((pooled, c));
        }
        let mut f = self.dec0.forward(&skips[stages].0, s.levels[stages].n);
        let mut c = self.dec0.d_out;
        for (j, dec) in self.decoder.iter().enumerate() {
            let t = stages - 1 - j;
            let lv = &s.levels[t];
            let mut interp = vec![0f32; lv.n * c];
            for (row, &u) in interp.chunks_exact_mut(c).zip(&lv.up) {
                row.copy_from_slice(&f[u as usize * c..(u as usize + 1) * c]);
            }
            let (skip, cs) = (&skips[t].0, skips[t].1);
            f = dec.forward_parts(&[(skip, cs), (&interp, c)], lv.n);
            c = dec.d_out;
        }
        let h = self.head[0].forward(&f, n0);
        let h = self.head[1].forward(&h, n0);
        let logits = self.head[2].forward(&h, n0);
        debug_assert_eq!(logits.len(), n0 * self.classes);
        logits
    }

    /// Per-point class probabilities of one crop (softmax of [`Engine::logits`]).
    pub fn probabilities(&self, s: &Sample) -> Vec<f32> {
        let mut p = self.logits(s);
        softmax_rows(&mut p, self.classes);
        p
    }

    /// # Shapes
    /// - `x`: `[n, d_in]` → `[n, 2·d]`
    fn heb(&self, b: &HebW, x: &[f32], g: &Geo<'_>) -> Vec<f32> {
        let f = b.mlp_in.forward(x, g.n);
        let f = self.unit(&b.unit1, &f, b.mlp_in.d_out, g);
        let cf = b.unit1.fuse.as_ref().map_or_else(|| agg_out(&b.unit1.branches[0].1), |d| d.d_out);
        let f = self.unit(&b.unit2, &f, cf, g);
        let mut y = b.mlp_out.forward(&f, g.n);
        let sc = b.shortcut.forward(x, g.n);
        for (y, s) in y.iter_mut().zip(&sc) {
            *y = leaky(*y + s);
        }
        y
    }

    /// # Shapes
    /// - `feat`: `[n, cf]` → `[n, d_out]`
    fn unit(&self, u: &UnitW, feat: &[f32], cf: usize, g: &Geo<'_>) -> Vec<f32> {
        let outs: Vec<(Vec<f32>, usize)> =
            u.branches.iter().map(|(r, a, nb)| (self.branch(r, a, *nb, feat, cf, g), agg_out(a))).collect();
        match &u.fuse {
            Some(fuse) => {
                let parts: Vec<(&[f32], usize)> = outs.iter().map(|(v, c)| (v.as_slice(), *c)).collect();
                fuse.forward_parts(&parts, g.n)
            }
            None => outs.into_iter().next().map(|(v, _)| v).unwrap_or_default(),
        }
    }

    /// RCE + aggregation over one neighbourhood.
    ///
    /// # Shapes
    /// - `feat`: `[n, cf]` → `[n, d_out]`
    fn branch(&self, r: &RceW, a: &AggW, nb: Neighbourhood, feat: &[f32], cf: usize, g: &Geo<'_>) -> Vec<f32> {
        let n = g.n;
        let ce = r.ce;
        let c = ce + cf;
        // The per-point part of RCE's map: [P_i, N_i] · Wq + shift.
        let width = if self.normals { 6 } else { 3 };
        let mut point_in = Vec::with_capacity(n * width);
        for i in 0..n {
            point_in.extend_from_slice(&g.xyz[i]);
            if self.normals {
                point_in.extend_from_slice(&g.normals[i]);
            }
        }
        let mut pq = vec![0f32; n * ce];
        matmul(&mut pq, ce, &point_in, width, &r.wq, ce, n, width, ce, false);
        bias_act(&mut pq, &r.shift, false);
        let ctx = Pairs { r, nb, g, pq: &pq };
        match a {
            AggW::Cau { ws, bs, v, hs, hb, heads, mlp } => {
                let h = *heads;
                let ch = c / h;
                // The feature part of the scores and values, once per point.
                let mut sn = vec![0f32; n * h];
                matmul(&mut sn, h, feat, cf, &ws[ce * h..], h, n, cf, h, false);
                bias_act(&mut sn, bs, false);
                let mut gv = vec![0f32; n * c];
                matmul(&mut gv, c, feat, cf, &v[ce * c..], c, n, cf, c, false);
                let mut u = vec![0f32; n * h * ce];
                let mut att = vec![0f32; n * c];
                let inputs = CauIn { ws_enc: &ws[..ce * h], sn: &sn, gv: &gv, heads: h };
                cau_points(&ctx, &inputs, &mut u, &mut att);
                // Each head's weighed encodings through that head's value columns.
                for hd in 0..h {
                    matmul(&mut att[hd * ch..], c, &u[hd * ce..], h * ce, &v[hd * ch..], c, n, ce, ch, true);
                }
                cau_global(&mut att, hs, *hb, h);
                mlp.forward(&att, n)
            }
            AggW::Att { ws, mlp } => {
                let mut gs = vec![0f32; n * c];
                matmul(&mut gs, c, feat, cf, &ws[ce * c..], c, n, cf, c, false);
                let mut out = vec![0f32; n * c];
                att_points(&ctx, &ws[..ce * c], &gs, feat, cf, &mut out);
                mlp.forward(&out, n)
            }
        }
    }
}

/// Output width of an aggregation.
fn agg_out(a: &AggW) -> usize {
    match a {
        AggW::Cau { mlp, .. } | AggW::Att { mlp, .. } => mlp.d_out,
    }
}

/// What the per-pair loops share: RCE's weights, the neighbourhood, the level, and RCE's
/// per-point part `pq` (`[n, ce]`).
struct Pairs<'a> {
    r: &'a RceW,
    nb: Neighbourhood,
    g: &'a Geo<'a>,
    pq: &'a [f32],
}

/// Per-point buffers of the pair loops, reused from point to point.
struct Scratch {
    /// `[k, ce]`: RCE's encoding of each pair.
    enc: Vec<f32>,
    /// The neighbours' indices.
    who: Vec<usize>,
    /// Per pair: offset x, y, z and distance.
    off: Vec<[f32; 4]>,
    /// Per pair: DWM's inputs (distance, cos angle), then its weights.
    dist: Vec<f32>,
    cos: Vec<f32>,
    wd: Vec<f32>,
    hidden: Vec<f32>,
}

impl Scratch {
    fn new(k: usize, ce: usize) -> Self {
        Self {
            enc: vec![0.0; k * ce],
            who: vec![0; k],
            off: vec![[0.0; 4]; k],
            dist: vec![0.0; k],
            cos: vec![0.0; k],
            wd: vec![0.0; k],
            hidden: vec![0.0; k],
        }
    }
}

/// RCE's encodings of point `i`'s `k` pairs into `s.enc` (`[k, ce]`), the neighbours'
/// indices into `s.who`.
#[inline(always)]
fn encode(p: &Pairs<'_>, i: usize, s: &mut Scratch, ce: usize, k: usize) {
    let (r, g) = (p.r, p.g);
    let (pi, ni) = (g.xyz[i], g.normals[i]);
    for j in 0..k {
        let q = g.lv.neighbour(i, j, p.nb) as usize;
        s.who[j] = q;
        let pj = g.xyz[q];
        let d = [pi[0] - pj[0], pi[1] - pj[1], pi[2] - pj[2]];
        let dist = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2] + 1e-12).sqrt();
        s.off[j] = [d[0], d[1], d[2], dist];
        s.dist[j] = dist;
        s.cos[j] = -(d[0] * ni[0] + d[1] * ni[1] + d[2] * ni[2]) / (dist + 1e-6);
    }
    if let Some(Dwm { w1, b1, w2, b2 }) = &r.dwm {
        // f = 8-wide hidden layer → score, one hidden unit at a time over all pairs.
        s.wd[..k].fill(*b2);
        for u in 0..8 {
            let (wa, wb) = (w1[u], if r.normals { w1[8 + u] } else { 0.0 });
            for ((h, d), c) in s.hidden[..k].iter_mut().zip(&s.dist[..k]).zip(&s.cos[..k]) {
                *h = leaky(b1[u] + d * wa + c * wb);
            }
            axpy(&mut s.wd[..k], w2[u], &s.hidden[..k]);
        }
        softmax_in_place(&mut s.wd[..k]);
    }
    let base = &p.pq[i * ce..(i + 1) * ce];
    for j in 0..k {
        let e = &mut s.enc[j * ce..(j + 1) * ce];
        let o = s.off[j];
        let w4 = if r.dwm.is_some() { s.wd[j] } else { 0.0 };
        let (w0, rest) = r.wp.split_at(ce);
        let (w1, rest) = rest.split_at(ce);
        let (w2, rest) = rest.split_at(ce);
        let (w3, rest) = rest.split_at(ce);
        // Without DWM there is no fifth row; its weight is then 0.
        let w5 = if r.dwm.is_some() { &rest[..ce] } else { w3 };
        let rows = w0.iter().zip(&w1[..ce]).zip(&w2[..ce]).zip(&w3[..ce]).zip(&w5[..ce]);
        for ((e, b), ((((a0, a1), a2), a3), a5)) in e.iter_mut().zip(&base[..ce]).zip(rows) {
            *e = leaky(b + o[0] * a0 + o[1] * a1 + o[2] * a2 + o[3] * a3 + w4 * a5);
        }
    }
}

/// `Σ a_i b_i` in eight lanes (which vectorise), summed at the end.
#[inline(always)]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for l in 0..8 {
            acc[l] += x[l] * y[l];
        }
    }
    let mut s = 0.0;
    for (x, y) in ra.iter().zip(rb) {
        s += x * y;
    }
    s + acc.iter().sum::<f32>()
}

/// The largest of `v` (−∞ for none), in eight lanes.
#[inline(always)]
fn max_of(v: &[f32]) -> f32 {
    let mut acc = [f32::NEG_INFINITY; 8];
    let c = v.chunks_exact(8);
    let mut m = c.remainder().iter().copied().fold(f32::NEG_INFINITY, f32::max);
    for x in c {
        for l in 0..8 {
            acc[l] = if x[l] > acc[l] { x[l] } else { acc[l] };
        }
    }
    for a in acc {
        m = m.max(a);
    }
    m
}

/// The sum of `v`, in eight lanes.
#[inline(always)]
fn sum_of(v: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let c = v.chunks_exact(8);
    let mut s: f32 = c.remainder().iter().sum();
    for x in c {
        for l in 0..8 {
            acc[l] += x[l];
        }
    }
    for a in acc {
        s += a;
    }
    s
}

/// In place, a softmax of `v`.
#[inline(always)]
fn softmax_in_place(v: &mut [f32]) {
    let m = max_of(v);
    for x in v.iter_mut() {
        *x = exp(*x - m);
    }
    let inv = 1.0 / sum_of(v);
    v.iter_mut().for_each(|x| *x *= inv);
}

/// The widest encoding and head row the CAU kernel sums on the stack.
const MAX_ROW: usize = 256;

/// CAU's per-point inputs: the encoding's rows of the score map (`[ce, H]`), and the
/// feature part of the scores (`sn`, `[n, H]`, bias included) and of the values (`gv`,
/// `[n, c]`), once per point.
#[derive(Clone, Copy)]
struct CauIn<'a> {
    ws_enc: &'a [f32],
    sn: &'a [f32],
    gv: &'a [f32],
    heads: usize,
}

/// CAU's local attention for every point: per head the softmax over the `k` pairs of
/// `enc_ij · Ws_enc + sn_j`, then the weighed sums of the encodings (`u`, `[n, H, ce]`)
/// and of the neighbours' value rows (`att`, `[n, c]`, head-major, zeroed by the caller).
/// Four heads (the shipped networks') run eight points at a time ([`cau_lanes`]: 1.1–1.55×
/// the fixed-width point-at-a-time kernels it replaced, by stage), other head counts a
/// point at a time.
fn cau_points(p: &Pairs<'_>, a: &CauIn<'_>, u: &mut [f32], att: &mut [f32]) {
    if a.heads == 4 {
        cau_lanes(p, a, u, att);
    } else {
        cau_points_one(p, a, u, att);
    }
}

multiversion! {
    /// [`cau_points`] a point at a time, for any head count (the shipped networks' 4 heads
    /// run [`cau_lanes`]).
    fn cau_points_one(p: &Pairs<'_>, a: &CauIn<'_>, u: &mut [f32], att: &mut [f32]) {
        let CauIn { ws_enc, sn, gv, heads: h } = *a;
        let (n, k, ce) = (p.g.n, p.nb.k, p.r.ce);
        let ch = att.len() / n.max(1) / h.max(1);
        let c = h * ch;
        // The encoding's score columns as rows, head by head ([H, ce]).
        let mut wst = vec![0f32; h * ce];
        for e in 0..ce {
            for hd in 0..h {
                wst[hd * ce + e] = ws_enc[e * h + hd];
            }
        }
        let mut scratch = Scratch::new(k, ce);
        // Scores, head-major: [H, k].
        let mut sc = vec![0f32; h * k];
        let mut acc = [0f32; MAX_ROW];
        for i in 0..n {
            encode(p, i, &mut scratch, ce, k);
            let (enc, who) = (&scratch.enc, &scratch.who);
            for hd in 0..h {
                let w = &wst[hd * ce..(hd + 1) * ce];
                for j in 0..k {
                    sc[hd * k + j] = sn[who[j] * h + hd] + dot(&enc[j * ce..(j + 1) * ce], w);
                }
            }
            for hd in 0..h {
                softmax_in_place(&mut sc[hd * k..(hd + 1) * k]);
            }
            let ui = &mut u[i * h * ce..(i + 1) * h * ce];
            let ai = &mut att[i * c..(i + 1) * c];
            // Each head's sums in a stack row (the engine takes no wider rows: `UnitW::new`).
            for hd in 0..h {
                let w = &sc[hd * k..(hd + 1) * k];
                let a = &mut acc[..ce];
                a.fill(0.0);
                for (j, &wj) in w.iter().enumerate() {
                    axpy(a, wj, &enc[j * ce..(j + 1) * ce]);
                }
                ui[hd * ce..(hd + 1) * ce].copy_from_slice(a);
                let a = &mut acc[..ch];
                a.fill(0.0);
                for (&q, &wj) in who.iter().zip(w) {
                    axpy(a, wj, &gv[q * c + hd * ch..q * c + (hd + 1) * ch]);
                }
                ai[hd * ch..(hd + 1) * ch].copy_from_slice(a);
            }
        }
    }
}

/// Points a [`cau_lanes`] group holds, one per vector lane.
const LANES: usize = 8;

/// A value per lane (per point of a group).
type Row = [f32; LANES];

/// [`cau_points`] eight points at a time, for 4 heads: every per-pair quantity is held as
/// a [`Row`] (one lane per point), so each step is one full-width vector operation
/// whatever the widths are (a point at a time, the first stage's rows of 8 and 4 filled
/// a half or a quarter of a vector). The steps are compiled apart ([`multiversion!`]),
/// where each vectorises over its lanes. The sums run in [`cau_points_one`]'s order, the
/// softmaxes' totals aside, so the two agree to float rounding.
fn cau_lanes(p: &Pairs<'_>, a: &CauIn<'_>, u: &mut [f32], att: &mut [f32]) {
    const H: usize = 4;
    let CauIn { ws_enc, sn, gv, .. } = *a;
    let (r, g) = (p.r, p.g);
    let (n, k, ce) = (g.n, p.nb.k, r.ce);
    let ch = att.len() / n.max(1) / H;
    let rows: Vec<&[f32]> = r.wp.chunks_exact(ce).collect();
    let zero = vec![0f32; ce];
    // Without DWM there is no fifth row; its weight is then 0.
    let w5: &[f32] = if r.dwm.is_some() { rows[4] } else { &zero };
    let w = EncW { w0: rows[0], w1: rows[1], w2: rows[2], w3: rows[3], w5 };
    let mut who = vec![[0usize; LANES]; k];
    // Per pair: offset x, y, z, distance, cos angle; DWM's weight.
    let mut geo = vec![[0f32; LANES]; 5 * k];
    let mut wd = vec![[0f32; LANES]; k];
    let mut base = vec![[0f32; LANES]; ce];
    let mut enc = vec![[0f32; LANES]; k * ce];
    let mut sc = vec![[0f32; LANES]; H * k];
    let mut us = vec![[0f32; LANES]; H * ce];
    for i0 in (0..n).step_by(LANES) {
        let live = (n - i0).min(LANES);
        // A short last group repeats its last point in the spare lanes (not written out).
        let at = |l: usize| i0 + l.min(live - 1);
        for l in 0..LANES {
            let i = at(l);
            let (pi, ni) = (g.xyz[i], g.normals[i]);
            for j in 0..k {
                let q = g.lv.neighbour(i, j, p.nb) as usize;
                who[j][l] = q;
                let pj = g.xyz[q];
                let d = [pi[0] - pj[0], pi[1] - pj[1], pi[2] - pj[2]];
                geo[5 * j][l] = d[0];
                geo[5 * j + 1][l] = d[1];
                geo[5 * j + 2][l] = d[2];
                geo[5 * j + 4][l] = d[0] * ni[0] + d[1] * ni[1] + d[2] * ni[2];
            }
            for (e, b) in base.iter_mut().enumerate() {
                b[l] = p.pq[i * ce + e];
            }
        }
        lanes_geometry(&mut geo);
        match &r.dwm {
            Some(d) => lanes_dwm(&mut wd, &geo, d, r.normals),
            None => wd.iter_mut().for_each(|x| *x = [0.0; LANES]),
        }
        lanes_encode(&mut enc, &base, &geo, &wd, &w);
        for j in 0..k {
            for l in 0..LANES {
                let q = who[j][l];
                for hd in 0..H {
                    sc[hd * k + j][l] = sn[q * H + hd];
                }
            }
        }
        lanes_scores(&mut sc, &enc, ws_enc, k);
        lanes_weigh(&mut us, &sc, &enc, k);
        for l in 0..live {
            let i = i0 + l;
            for (x, row) in u[i * H * ce..(i + 1) * H * ce].iter_mut().zip(&us) {
                *x = row[l];
            }
        }
        let vin = ValuesIn { who: &who, sc: &sc, gv, i0, live, k, ch };
        match ch {
            4 => lanes_values::<4>(att, &vin),
            8 => lanes_values::<8>(att, &vin),
            16 => lanes_values::<16>(att, &vin),
            32 => lanes_values::<32>(att, &vin),
            64 => lanes_values::<64>(att, &vin),
            128 => lanes_values::<128>(att, &vin),
            _ => lanes_values::<0>(att, &vin),
        }
    }
}

/// What [`lanes_values`] reads for one group of points: the neighbours (`[k]` rows of
/// lanes), the heads' weights (`[4, k]` rows), the value rows (`[n, 4·ch]`), the group's
/// first point, how many of its lanes are points, and the widths.
#[derive(Clone, Copy)]
struct ValuesIn<'a> {
    who: &'a [[usize; LANES]],
    sc: &'a [Row],
    gv: &'a [f32],
    i0: usize,
    live: usize,
    k: usize,
    ch: usize,
}

/// The weighed sums of the neighbours' value rows into `att` (`[n, 4·CH]`, zeroed): a
/// point at a time, each head's row of `CH` columns (0: any width, `v.ch`).
fn lanes_values<const CH: usize>(att: &mut [f32], v: &ValuesIn<'_>) {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx2,fma")]
        fn avx2<const CH: usize>(att: &mut [f32], v: &ValuesIn<'_>) {
            lanes_values_imp::<CH>(att, v)
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            // SAFETY: the CPU has AVX2 and FMA, checked just above.
            return unsafe { avx2::<CH>(att, v) };
        }
    }
    lanes_values_imp::<CH>(att, v)
}

#[inline(always)]
fn lanes_values_imp<const CH: usize>(att: &mut [f32], v: &ValuesIn<'_>) {
    let ValuesIn { who, sc, gv, i0, live, k, ch } = *v;
    let ch = if CH > 0 { CH } else { ch };
    let c = 4 * ch;
    for l in 0..live {
        let ai = &mut att[(i0 + l) * c..(i0 + l + 1) * c];
        for j in 0..k {
            let q = who[j][l];
            let row = &gv[q * c..(q + 1) * c];
            for ((dst, src), hd) in ai.chunks_exact_mut(ch).zip(row.chunks_exact(ch)).zip(0..4) {
                let w = sc[hd * k + j][l];
                for (d, s) in dst.iter_mut().zip(src) {
                    *d += w * s;
                }
            }
        }
    }
}

/// RCE's pair rows: offset x, y, z, distance, then DWM's row (`[5, ce]`).
struct EncW<'a> {
    w0: &'a [f32],
    w1: &'a [f32],
    w2: &'a [f32],
    w3: &'a [f32],
    w5: &'a [f32],
}

multiversion! {
    /// Per pair (`geo`: rows of x, y, z, ·, n·d), the distance and the cos angle.
    #[allow(clippy::needless_range_loop)]
    fn lanes_geometry(geo: &mut [Row]) {
        for o in geo.chunks_exact_mut(5) {
            for l in 0..LANES {
                let dist = (o[0][l] * o[0][l] + o[1][l] * o[1][l] + o[2][l] * o[2][l] + 1e-12).sqrt();
                o[3][l] = dist;
                o[4][l] = -o[4][l] / (dist + 1e-6);
            }
        }
    }
}

multiversion! {
    /// DWM's weights over the pairs: f = 8-wide hidden layer → score, then the softmax.
    fn lanes_dwm(wd: &mut [Row], geo: &[Row], d: &Dwm, normals: bool) {
        for row in wd.iter_mut() {
            *row = [d.b2; LANES];
        }
        for hu in 0..8 {
            let (wa, wb, b1, w2) = (d.w1[hu], if normals { d.w1[8 + hu] } else { 0.0 }, d.b1[hu], d.w2[hu]);
            for (x, o) in wd.iter_mut().zip(geo.chunks_exact(5)) {
                for l in 0..LANES {
                    let hidden = leaky(b1 + o[3][l] * wa + o[4][l] * wb);
                    x[l] += w2 * hidden;
                }
            }
        }
        softmax_rows_lanes(wd);
    }
}

multiversion! {
    /// RCE's encodings `enc` (`[k, ce]` rows): leaky(base + offset · W + w_ij · W5).
    fn lanes_encode(enc: &mut [Row], base: &[Row], geo: &[Row], wd: &[Row], w: &EncW<'_>) {
        let ce = base.len();
        for ((rows, o), w4) in enc.chunks_exact_mut(ce).zip(geo.chunks_exact(5)).zip(wd) {
            for (e, row) in rows.iter_mut().enumerate() {
                let (a0, a1, a2, a3, a5) = (w.w0[e], w.w1[e], w.w2[e], w.w3[e], w.w5[e]);
                for l in 0..LANES {
                    row[l] = leaky(base[e][l] + o[0][l] * a0 + o[1][l] * a1 + o[2][l] * a2 + o[3][l] * a3 + w4[l] * a5);
                }
            }
        }
    }
}

multiversion! {
    /// CAU's scores (`sc`, `[4, k]` rows, holding the feature part): plus `enc · Ws`, then
    /// each head's softmax over the pairs.
    fn lanes_scores(sc: &mut [Row], enc: &[Row], ws: &[f32], k: usize) {
        let ce = enc.len() / k.max(1);
        for (j, rows) in enc.chunks_exact(ce).enumerate() {
            let mut s = [sc[j], sc[k + j], sc[2 * k + j], sc[3 * k + j]];
            for (x, w) in rows.iter().zip(ws.chunks_exact(4)) {
                for (s, &w) in s.iter_mut().zip(w) {
                    for l in 0..LANES {
                        s[l] += x[l] * w;
                    }
                }
            }
            for (hd, s) in s.into_iter().enumerate() {
                sc[hd * k + j] = s;
            }
        }
        for head in sc.chunks_exact_mut(k.max(1)) {
            softmax_rows_lanes(head);
        }
    }
}

multiversion! {
    /// Each head's weighed sum of the encodings (`us`, `[4, ce]` rows).
    fn lanes_weigh(us: &mut [Row], sc: &[Row], enc: &[Row], k: usize) {
        let ce = us.len() / 4;
        us.iter_mut().for_each(|x| *x = [0.0; LANES]);
        for (j, rows) in enc.chunks_exact(ce).enumerate() {
            for (hd, acc) in us.chunks_exact_mut(ce).enumerate() {
                let w = sc[hd * k + j];
                for (y, x) in acc.iter_mut().zip(rows) {
                    for l in 0..LANES {
                        y[l] += w[l] * x[l];
                    }
                }
            }
        }
    }
}

/// In place, per lane, a softmax over the rows of `v`.
#[inline(always)]
fn softmax_rows_lanes(v: &mut [Row]) {
    let mut m = [f32::NEG_INFINITY; LANES];
    for row in v.iter() {
        for l in 0..LANES {
            m[l] = if row[l] > m[l] { row[l] } else { m[l] };
        }
    }
    for row in v.iter_mut() {
        for l in 0..LANES {
            row[l] = exp(row[l] - m[l]);
        }
    }
    let mut total = [0f32; LANES];
    for row in v.iter() {
        for l in 0..LANES {
            total[l] += row[l];
        }
    }
    let inv = total.map(|t| 1.0 / t);
    for row in v.iter_mut() {
        for l in 0..LANES {
            row[l] *= inv[l];
        }
    }
}

multiversion! {
    /// CAU's global attention, in place on `att` (`[n, H, c/H]`): each head's summary
    /// scaled by `H ·` the softmax across heads of `a_h · hs + hb`.
    fn cau_global(att: &mut [f32], hs: &[f32], hb: f32, h: usize) {
        let ch = hs.len();
        let mut s = vec![0f32; h];
        for row in att.chunks_exact_mut(h * ch) {
            for (hd, a) in row.chunks_exact(ch).enumerate() {
                let mut v = hb;
                for (a, w) in a.iter().zip(hs) {
                    v += a * w;
                }
                s[hd] = v;
            }
            let m = s[..h].iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let mut total = 0.0;
            for v in s[..h].iter_mut() {
                *v = exp(*v - m);
                total += *v;
            }
            let scale = h as f32 / total;
            for (hd, a) in row.chunks_exact_mut(ch).enumerate() {
                let w = s[hd] * scale;
                a.iter_mut().for_each(|v| *v *= w);
            }
        }
    }
}

multiversion! {
    /// Attentive pooling for every point: per channel the softmax over the `k` pairs of
    /// `f_ij · Ws` (`f_ij = [enc_ij, feat_j]`), and the weighed sum of `f_ij` into `out`
    /// (`[n, c]`).
    fn att_points(p: &Pairs<'_>, ws_enc: &[f32], gs: &[f32], feat: &[f32], cf: usize, out: &mut [f32]) {
        let (k, ce, n) = (p.nb.k, p.r.ce, p.g.n);
        let c = ce + cf;
        let mut scratch = Scratch::new(k, ce);
        let mut sc = vec![0f32; k * c];
        let mut m = vec![0f32; c];
        let mut total = vec![0f32; c];
        for i in 0..n {
            encode(p, i, &mut scratch, ce, k);
            let (enc, who) = (&scratch.enc, &scratch.who);
            for j in 0..k {
                let s = &mut sc[j * c..(j + 1) * c];
                s.copy_from_slice(&gs[who[j] * c..(who[j] + 1) * c]);
                for (e, w) in enc[j * ce..(j + 1) * ce].iter().zip(ws_enc.chunks_exact(c)) {
                    axpy(s, *e, w);
                }
            }
            m.fill(f32::NEG_INFINITY);
            for s in sc.chunks_exact(c) {
                for (m, s) in m.iter_mut().zip(s) {
                    *m = m.max(*s);
                }
            }
            total.fill(0.0);
            for s in sc.chunks_exact_mut(c) {
                for ((s, m), t) in s.iter_mut().zip(&m).zip(total.iter_mut()) {
                    *s = exp(*s - m);
                    *t += *s;
                }
            }
            let o = &mut out[i * c..(i + 1) * c];
            o.fill(0.0);
            for j in 0..k {
                let s = &sc[j * c..(j + 1) * c];
                let fj = &feat[who[j] * cf..(who[j] + 1) * cf];
                for ((o, s), e) in o[..ce].iter_mut().zip(&s[..ce]).zip(&enc[j * ce..(j + 1) * ce]) {
                    *o += s * e;
                }
                for ((o, s), f) in o[ce..].iter_mut().zip(&s[ce..]).zip(fj) {
                    *o += s * f;
                }
            }
            for (o, t) in o.iter_mut().zip(&total) {
                *o /= t;
            }
        }
    }
}

multiversion! {
    /// Max over each of the first `m` points' neighbours (`nb`) of `x` (`[n, c]`) into
    /// `out` (`[m, c]`, filled with −∞ by the caller).
    fn pool_max(out: &mut [f32], x: &[f32], c: usize, lv: &SampleLevel, nb: Neighbourhood, m: usize) {
        for i in 0..m {
            let o = &mut out[i * c..(i + 1) * c];
            for j in 0..nb.k {
                let q = lv.neighbour(i, j, nb) as usize;
                for (o, v) in o.iter_mut().zip(&x[q * c..(q + 1) * c]) {
                    *o = o.max(*v);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::{collate, pyramid};
    use burn::tensor::Device;

    /// A crop of `n` scattered points (a tilted slab with clumps) with unit normals and
    /// features in the ranges real crops have.
    fn crop(n: usize, cfg: &NetConfig, seed: u64) -> Sample {
        let mut next = crate::test_util::uniform(seed);
        let xyz: Vec<[f32; 3]> = (0..n)
            .map(|i| {
                let (x, y) = (12.0 * next(), 12.0 * next());
                let z = if i % 7 == 0 { 3.0 * (next() + 0.5) } else { 0.05 * x + 0.1 * next() };
                [x, y, z]
            })
            .collect();
        let normals: Vec<[f32; 3]> = (0..n)
            .map(|_| {
                let v = [0.3 * next(), 0.3 * next(), 1.0];
                let l = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
                v.map(|c| c / l)
            })
            .collect();
        let features = (0..n)
            .map(|i| {
                let (p, q) = (xyz[i], normals[i]);
                [p[0], p[1], p[2], q[0], q[1], q[2], next() + 0.5, 1.0, 0.0, 0.0, 0.0, 0.0]
            })
            .collect();
        let levels = pyramid(&xyz, cfg);
        Sample { points: (0..n as u32).collect(), features, xyz, normals, labels: vec![0; n], levels }
    }

    /// The largest difference between the fused and the burn logits, and the largest
    /// logit, on one crop.
    fn compare(model: &TjyRoadNet, cfg: &NetConfig, n: usize, seed: u64) -> (f32, f32) {
        let device = Device::flex();
        let s = crop(n, cfg, seed);
        let want: Vec<f32> =
            model.forward(&collate(std::slice::from_ref(&s), cfg, &device)).into_data().try_to_vec().unwrap();
        let got = Engine::new(model, cfg).unwrap().logits(&s);
        assert_eq!(got.len(), want.len());
        let diff = got.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
        (diff, want.iter().map(|v| v.abs()).fold(0f32, f32::max))
    }

    #[test]
    fn fused_logits_equal_burns_for_every_variant() {
        let device = Device::flex();
        let full = NetConfig::laser(7).scaled(0.5);
        let variants = [
            ("full", full.clone()),
            ("baseline", NetConfig::baseline(7).scaled(0.5)),
            ("no normals", NetConfig { normals: false, ..full.clone() }),
            ("no DWM", NetConfig { dwm: false, ..full.clone() }),
            ("no MSNS", NetConfig { msns: false, ..full.clone() }),
            ("attentive pooling", NetConfig { cau: false, ..full.clone() }),
            ("no dilation", NetConfig { dilation: false, ..full.clone() }),
            ("image", NetConfig::image(5).scaled(0.5)),
            // Other head counts run the point-at-a-time kernel.
            ("2 heads", NetConfig { heads: 2, ..NetConfig::laser(7) }.scaled(0.5)),
        ];
        // 1,000 points: levels of 250, 62 and 15, so the last group of eight is short.
        for ((name, cfg), n) in variants.into_iter().zip([1024, 1000].into_iter().cycle()) {
            let model = TjyRoadNet::new(&cfg, &device);
            let (diff, scale) = compare(&model, &cfg, n, 3);
            assert!(diff <= 1e-4 * scale.max(1.0), "{name}: logits differ by {diff} (largest {scale})");
        }
    }

    #[test]
    fn fused_logits_equal_burns_with_the_shipped_weights() {
        let device = Device::flex();
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models");
        for name in ["laser", "image"] {
            let (model, cfg) = crate::io::load_model(&root.join(name), &device).unwrap();
            let (diff, scale) = compare(&model, &cfg, 4096, 5);
            assert!(diff <= 1e-4 * scale.max(1.0), "{name}: logits differ by {diff} (largest {scale})");
        }
    }

    #[test]
    fn exp_matches_the_library_to_float_rounding() {
        let mut worst = 0f32;
        let mut x = -87.0f32;
        while x < 88.0 {
            let (a, b) = (exp(x), x.exp());
            worst = worst.max(((a - b) / b).abs());
            x += 0.0137;
        }
        assert!(worst < 1e-6, "worst relative error {worst}");
        assert_eq!(exp(-100.0), 0.0);
        assert_eq!(exp(0.0), 1.0);
    }
}
