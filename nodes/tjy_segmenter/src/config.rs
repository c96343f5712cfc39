//! The network's configuration: sizes, and one switch per component of TJYRoad-Net, so the
//! RandLA-Net-style baseline and every ablation are one flag away.
//!
//! Stored as JSON beside the weights (`MODEL.json` + `MODEL.bpk`), so a model file
//! always says what it is.

use serde::{Deserialize, Serialize};

/// Number of input features per point; see [`crate::data::features`].
pub const IN_FEATURES: usize = 12;

/// One neighbourhood a module gathers over: the `k` nearest taken with a stride of
/// `dilation` from the sorted neighbour list (dilation 1 = the plain k nearest).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub struct Neighbourhood {
    pub k: usize,
    pub dilation: usize,
}

impl Neighbourhood {
    /// How many sorted neighbours this neighbourhood reaches into.
    pub fn span(self) -> usize {
        (self.k - 1) * self.dilation + 1
    }
}

/// TJYRoad-Net's configuration (paper §3).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NetConfig {
    pub num_classes: usize,
    /// Neighbours per point (K).
    pub k: usize,
    /// Per encoder stage `d`: the stage outputs `2·d` features (RandLA convention; the paper's
    /// 32, 128, 256, 512 are `2·d` for `d` = 16, 64, 128, 256). Four stages give the 8-layer
    /// (4 encoder + 4 decoder) laser network, five the 10-layer image network.
    pub dims: Vec<usize>,
    /// Random-sampling ratio between stages (N/4, N/16, …).
    pub sub_ratio: usize,
    /// RCE sees the centre point's normal (and DWM the normal–offset angle).
    pub normals: bool,
    /// MSNS: RCE encodes several neighbourhood sizes (`msns_k`), not only `k`.
    pub msns: bool,
    pub msns_k: Vec<usize>,
    /// DWM: learned softmax weights from distance (and angle) join the encoding.
    pub dwm: bool,
    /// CAU (multi-head local + cross-head global attention); off = RandLA attentive pooling.
    pub cau: bool,
    pub heads: usize,
    /// The expansion block's last aggregation over dilated neighbourhoods (`dilations`).
    pub dilation: bool,
    pub dilations: Vec<usize>,
    /// Dropout before the last head layer.
    pub dropout: f64,
    /// Per-class offsets added to the log of each point's mean predicted probability
    /// before the argmax (empty: none). Class-balanced training shifts the network's
    /// priors towards the rare classes; `tjy segment calibrate` fits these offsets on
    /// validation clouds to undo that shift ([`crate::calibrate`]).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub class_bias: Vec<f64>,
}

impl NetConfig {
    /// The full TJYRoad-Net, 8-layer laser variant.
    pub fn laser(num_classes: usize) -> Self {
        Self {
            num_classes,
            k: 16,
            dims: vec![16, 64, 128, 256],
            sub_ratio: 4,
            normals: true,
            msns: true,
            msns_k: vec![8, 16],
            dwm: true,
            cau: true,
            heads: 4,
            dilation: true,
            dilations: vec![2, 4, 6],
            dropout: 0.5,
            class_bias: Vec::new(),
        }
    }

    /// The 10-layer image variant (one more stage).
    pub fn image(num_classes: usize) -> Self {
        Self { dims: vec![16, 64, 128, 256, 512], ..Self::laser(num_classes) }
    }

    /// The RandLA-Net-style baseline: every TJYRoad-Net component off.
    pub fn baseline(num_classes: usize) -> Self {
        Self { normals: false, msns: false, dwm: false, cau: false, dilation: false, ..Self::laser(num_classes) }
    }

    /// Scale every stage width by `f` (rounded to a multiple of `heads` and of 2): small
    /// test models.
    pub fn scaled(mut self, f: f64) -> Self {
        let h = if self.heads.is_multiple_of(2) { self.heads.max(2) } else { 2 * self.heads };
        for d in &mut self.dims {
            *d = (((*d as f64 * f) / h as f64).round() as usize).max(1) * h;
        }
        self
    }

    pub fn stages(&self) -> usize {
        self.dims.len()
    }

    /// The neighbourhood sizes RCE encodes.
    pub fn rce_scales(&self) -> Vec<usize> {
        if self.msns {
            self.msns_k.clone()
        } else {
            vec![self.k]
        }
    }

    /// The neighbourhoods the expansion block's last aggregation uses.
    pub fn last_neighbourhoods(&self) -> Vec<Neighbourhood> {
        if self.dilation {
            self.dilations.iter().map(|&d| Neighbourhood { k: self.k, dilation: d }).collect()
        } else {
            vec![Neighbourhood { k: self.k, dilation: 1 }]
        }
    }

    /// The neighbourhoods RCE encodes (the scales, then the last aggregation's), sorted:
    /// those the data side computes pair geometry for.
    pub fn rce_neighbourhoods(&self) -> Vec<Neighbourhood> {
        let mut v: Vec<Neighbourhood> =
            self.rce_scales().into_iter().map(|k| Neighbourhood { k, dilation: 1 }).collect();
        v.extend(self.last_neighbourhoods());
        v.sort();
        v.dedup();
        v
    }

    /// Every neighbourhood the data must provide per level, sorted, first the plain `k`.
    pub fn neighbourhoods(&self) -> Vec<Neighbourhood> {
        let mut v = vec![Neighbourhood { k: self.k, dilation: 1 }];
        v.extend(self.rce_neighbourhoods());
        v.sort();
        v.dedup();
        v
    }

    /// Sorted neighbours each point needs (the widest span).
    pub fn max_span(&self) -> usize {
        self.neighbourhoods().iter().map(|n| n.span()).max().unwrap_or(self.k)
    }

    /// Checks the configuration is buildable.
    ///
    /// # Errors
    /// A message naming the first inconsistent setting.
    pub fn validate(&self) -> Result<(), String> {
        if self.num_classes < 2 {
            return Err(format!("num_classes is {}; at least 2", self.num_classes));
        }
        if self.k < 2 {
            return Err(format!("k is {}; at least 2", self.k));
        }
        if self.dims.is_empty() {
            return Err("dims is empty: at least one encoder stage".into());
        }
        if self.sub_ratio < 2 {
            return Err(format!("sub_ratio is {}; at least 2", self.sub_ratio));
        }
        if self.msns && (self.msns_k.is_empty() || self.msns_k.iter().any(|&k| k < 2)) {
            return Err(format!("msns_k {:?}: every scale at least 2", self.msns_k));
        }
        if self.dilation && (self.dilations.is_empty() || self.dilations.contains(&0)) {
            return Err(format!("dilations {:?}: every rate at least 1", self.dilations));
        }
        if self.heads == 0 {
            return Err("heads is 0".into());
        }
        for &d in &self.dims {
            if d < 2 || d % 2 != 0 {
                return Err(format!("stage width {d} must be even and ≥ 2"));
            }
            if self.cau && d % self.heads != 0 {
                return Err(format!("stage width {d} must be a multiple of heads ({})", self.heads));
            }
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return Err(format!("dropout {} not in [0, 1)", self.dropout));
        }
        if !self.class_bias.is_empty() && self.class_bias.len() != self.num_classes {
            return Err(format!("class_bias has {} values for {} classes", self.class_bias.len(), self.num_classes));
        }
        if let Some(b) = self.class_bias.iter().find(|b| !b.is_finite()) {
            return Err(format!("class_bias holds {b}: every offset must be finite"));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_validate_and_neighbourhoods_cover_them() {
        for c in [NetConfig::laser(7), NetConfig::image(7), NetConfig::baseline(7), NetConfig::laser(7).scaled(0.25)] {
            c.validate().unwrap();
            assert!(c.neighbourhoods().contains(&Neighbourhood { k: c.k, dilation: 1 }));
        }
        assert_eq!(NetConfig::laser(7).max_span(), 91);
        assert_eq!(NetConfig::baseline(7).max_span(), 16);
    }
}
