//! Seeded random messages for fidelity tests and fuzz-style checks (feature `random`).
//!
//! Values cover each type's full range (extremes included), strings of odd and even
//! lengths, and empty sequences, so that alignment and length handling are exercised.

use rand::{Rng as _, SeedableRng};

pub type Rng = rand_chacha::ChaCha8Rng;

pub fn rng(seed: u64) -> Rng {
    Rng::seed_from_u64(seed)
}

pub trait Random: Sized {
    fn random(rng: &mut Rng) -> Self;
}

macro_rules! random_int {
    ($($t:ty),*) => {$(
        impl Random for $t {
            fn random(rng: &mut Rng) -> Self {
                match rng.random_range(0..8) {
                    0 => <$t>::MIN,
                    1 => <$t>::MAX,
                    2 => 0,
                    _ => rng.random(),
                }
            }
        }
    )*};
}
random_int!(i8, u8, i16, u16, i32, u32, i64, u64);

macro_rules! random_float {
    ($($t:ty),*) => {$(
        impl Random for $t {
            fn random(rng: &mut Rng) -> Self {
                match rng.random_range(0..8) {
                    0 => <$t>::MAX,
                    1 => <$t>::MIN_POSITIVE,
                    2 => 0.0,
                    _ => (rng.random::<$t>() - 0.5) * 2.0e6,
                }
            }
        }
    )*};
}
random_float!(f32, f64);

impl Random for bool {
    fn random(rng: &mut Rng) -> Self {
        rng.random()
    }
}

impl Random for String {
    fn random(rng: &mut Rng) -> Self {
        let n = rng.random_range(0..18);
        (0..n).map(|_| char::from(rng.random_range(b'a'..=b'z'))).collect()
    }
}

impl<T: Random> Random for Vec<T> {
    fn random(rng: &mut Rng) -> Self {
        let n = if rng.random_range(0..4) == 0 { 0 } else { rng.random_range(1..6) };
        (0..n).map(|_| T::random(rng)).collect()
    }
}

impl<T: Random + Copy + Default, const N: usize> Random for [T; N] {
    fn random(rng: &mut Rng) -> Self {
        let mut a = [T::default(); N];
        for x in &mut a {
            *x = T::random(rng);
        }
        a
    }
}
