//! Segmentation metrics as the paper defines them: OA = Σ TP / N, IoU = TP / (TP + FP + FN)
//! per class, mIoU = the mean over the classes that have truth points (the others are
//! left out of the mean and listed).

use serde::Serialize;

/// A confusion matrix: `m[truth][pred]`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Confusion {
    pub m: Vec<Vec<u64>>,
}

impl Confusion {
    pub fn new(classes: usize) -> Self {
        Self { m: vec![vec![0; classes]; classes] }
    }

    pub fn classes(&self) -> usize {
        self.m.len()
    }

    /// Adds pairs; truth or prediction outside the classes (e.g. 255 = unlabelled) is skipped.
    pub fn add(&mut self, truth: &[u8], pred: &[u8]) {
        let c = self.classes();
        for (&t, &p) in truth.iter().zip(pred) {
            let (t, p) = (usize::from(t), usize::from(p));
            if t < c && p < c {
                self.m[t][p] += 1;
            }
        }
    }

    pub fn merge(&mut self, other: &Confusion) {
        for (a, b) in self.m.iter_mut().zip(&other.m) {
            for (x, y) in a.iter_mut().zip(b) {
                *x += y;
            }
        }
    }

    pub fn total(&self) -> u64 {
        self.m.iter().flatten().sum()
    }

    /// The figures, with class names from `names` (index = class).
    pub fn scores(&self, names: &[&str]) -> Scores {
        let c = self.classes();
        let total = self.total();
        let tp: u64 = (0..c).map(|i| self.m[i][i]).sum();
        let mut iou = Vec::new();
        let mut absent = Vec::new();
        for i in 0..c {
            let name = names.get(i).map_or_else(|| format!("class_{i}"), |s| (*s).to_string());
            let truth: u64 = self.m[i].iter().sum();
            if truth == 0 {
                absent.push(name);
                continue;
            }
            let pred: u64 = (0..c).map(|t| self.m[t][i]).sum();
            let inter = self.m[i][i];
            iou.push((name, inter as f64 / (truth + pred - inter) as f64));
        }
        let miou = if iou.is_empty() { 0.0 } else { iou.iter().map(|(_, v)| v).sum::<f64>() / iou.len() as f64 };
        Scores { oa: if total == 0 { 0.0 } else { tp as f64 / total as f64 }, miou, iou, absent, points: total }
    }
}

/// OA, mIoU and per-class IoU.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Scores {
    pub oa: f64,
    pub miou: f64,
    /// Classes with truth points, in class order.
    pub iou: Vec<(String, f64)>,
    /// Classes without truth points (not in the mean).
    pub absent: Vec<String>,
    pub points: u64,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_definitions() {
        let mut c = Confusion::new(3);
        // truth 0 ×4 (3 right, 1 as 1), truth 1 ×2 (right), class 2 absent; one unlabelled.
        c.add(&[0, 0, 0, 0, 1, 1, 255], &[0, 0, 0, 1, 1, 1, 0]);
        let s = c.scores(&["a", "b", "c"]);
        assert_eq!(s.points, 6);
        assert!((s.oa - 5.0 / 6.0).abs() < 1e-12);
        assert_eq!(s.iou[0], ("a".to_string(), 0.75));
        assert!((s.iou[1].1 - 2.0 / 3.0).abs() < 1e-12);
        assert_eq!(s.absent, vec!["c".to_string()]);
        assert!((s.miou - (0.75 + 2.0 / 3.0) / 2.0).abs() < 1e-12);
    }
}
