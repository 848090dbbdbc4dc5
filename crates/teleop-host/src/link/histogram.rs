//! A fixed-size latency histogram: no allocation after construction, constant-time
//! recording, quantiles to within 1/[`SUB_BUCKETS`] of the value.
//!
//! Buckets are log-linear, as HdrHistogram's: values in microseconds, each power-of-two
//! octave split into [`SUB_BUCKETS`] equal buckets, so a bucket's width is at most 1/32 of
//! its lower edge (3.1 %). Below 32 us every microsecond is a bucket of its own; above
//! 2^[`OCTAVES`] us (about 16.8 s) values go into the last bucket (and are counted as
//! saturated). A quantile is reported as the midpoint of its bucket.

/// Buckets per power-of-two octave.
pub const SUB_BUCKETS: usize = 32;
/// Octaves covered above the first linear range (1 us to 2^24 us ~ 16.8 s).
pub const OCTAVES: usize = 20;
const N_BUCKETS: usize = SUB_BUCKETS * (OCTAVES + 1);

/// Fixed-bucket histogram of durations (recorded in seconds).
#[derive(Clone, Debug, PartialEq)]
pub struct LatencyHistogram {
    counts: Box<[u64; N_BUCKETS]>,
    count: u64,
    saturated: u64,
    max_s: f64,
    sum_s: f64,
}

impl Default for LatencyHistogram {
    fn default() -> Self {
        Self {
            counts: Box::new([0; N_BUCKETS]),
            count: 0,
            saturated: 0,
            max_s: 0.0,
            sum_s: 0.0,
        }
    }
}

/// Bucket of a value in whole microseconds.
fn bucket(us: u64) -> usize {
    if us < SUB_BUCKETS as u64 {
        return us as usize;
    }
    // Octave o >= 1 holds [32 * 2^(o-1), 32 * 2^o); its 32 buckets are 2^(o-1) us wide.
    let log2 = 63 - us.leading_zeros() as usize; // >= 5
    let octave = log2 - 4;
    let width_log2 = octave - 1;
    let sub = ((us >> width_log2) as usize) - SUB_BUCKETS;
    (octave * SUB_BUCKETS + sub).min(N_BUCKETS - 1)
}

/// `[lo, hi)` of a bucket in microseconds.
fn bucket_range(b: usize) -> (f64, f64) {
    let octave = b / SUB_BUCKETS;
    let sub = b % SUB_BUCKETS;
    if octave == 0 {
        return (sub as f64, sub as f64 + 1.0);
    }
    let width = (1u64 << (octave - 1)) as f64;
    let lo = (SUB_BUCKETS + sub) as f64 * width;
    (lo, lo + width)
}

impl LatencyHistogram {
    /// An empty histogram.
    pub fn new() -> Self {
        Self::default()
    }

    /// Records one duration (s); negative and non-finite values count as 0 and as
    /// saturated respectively.
    pub fn record(&mut self, s: f64) {
        let s = if s.is_nan() {
            f64::INFINITY
        } else {
            s.max(0.0)
        };
        let us = s * 1e6;
        let top = bucket_range(N_BUCKETS - 1).1;
        if us >= top {
            self.saturated += 1;
        }
        self.counts[bucket(us.min(top) as u64)] += 1;
        self.count += 1;
        if s.is_finite() {
            self.sum_s += s;
            self.max_s = self.max_s.max(s);
        }
    }

    /// Adds every sample of `other`.
    pub fn merge(&mut self, other: &LatencyHistogram) {
        for (a, b) in self.counts.iter_mut().zip(other.counts.iter()) {
            *a += b;
        }
        self.count += other.count;
        self.saturated += other.saturated;
        self.sum_s += other.sum_s;
        self.max_s = self.max_s.max(other.max_s);
    }

    /// Samples recorded.
    pub fn count(&self) -> u64 {
        self.count
    }

    /// Samples at or above the top of the range (about 16.8 s) or not finite.
    pub fn saturated(&self) -> u64 {
        self.saturated
    }

    /// Largest finite sample (s), exact; `None` when empty.
    pub fn max(&self) -> Option<f64> {
        (self.count > 0).then_some(self.max_s)
    }

    /// Mean of the finite samples (s); `None` when empty.
    pub fn mean(&self) -> Option<f64> {
        (self.count > 0).then(|| self.sum_s / self.count as f64)
    }

    /// The `p`-quantile (`p` in [0, 1]) in seconds: the midpoint of the bucket holding the
    /// sample of rank `round((n - 1) p)`, never above the largest sample; `None` when empty.
    pub fn quantile(&self, p: f64) -> Option<f64> {
        if self.count == 0 {
            return None;
        }
        let rank = ((self.count - 1) as f64 * p.clamp(0.0, 1.0)).round() as u64;
        let mut seen = 0;
        for (b, &c) in self.counts.iter().enumerate() {
            seen += c;
            if seen > rank {
                let (lo, hi) = bucket_range(b);
                return Some((0.5 * (lo + hi) * 1e-6).min(self.max_s));
            }
        }
        Some(self.max_s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buckets_tile_the_range_without_gaps() {
        let mut prev_hi = 0.0;
        for b in 0..N_BUCKETS {
            let (lo, hi) = bucket_range(b);
            assert_eq!(lo, prev_hi, "bucket {b} starts where {} ends", b.max(1) - 1);
            assert!(hi > lo);
            // Relative width <= 1/32 above the linear range.
            if lo >= SUB_BUCKETS as f64 {
                assert!((hi - lo) / lo <= 1.0 / SUB_BUCKETS as f64 + 1e-12);
            }
            // The bucket of its lower and its last microsecond is itself.
            assert_eq!(bucket(lo as u64), b);
            assert_eq!(bucket(hi as u64 - 1), b);
            prev_hi = hi;
        }
        assert!(prev_hi > 16.0e6, "covers 16 s, got {prev_hi} us");
    }

    #[test]
    fn quantiles_are_within_a_bucket_of_the_exact_ones() {
        let mut h = LatencyHistogram::new();
        // 1000 samples 0.1 ms .. 10 ms, log-spaced.
        let xs: Vec<f64> = (0..1000)
            .map(|i| 1e-4 * 100f64.powf(i as f64 / 999.0))
            .collect();
        for &x in &xs {
            h.record(x);
        }
        assert_eq!(h.count(), 1000);
        for p in [0.0, 0.1, 0.5, 0.9, 0.99, 1.0] {
            let exact = xs[((xs.len() - 1) as f64 * p).round() as usize];
            let q = h.quantile(p).expect("samples");
            assert!(
                (q - exact).abs() <= exact / SUB_BUCKETS as f64 + 1e-6,
                "p{p}: {q} vs {exact}"
            );
        }
        assert_eq!(h.max(), Some(*xs.last().expect("xs")));
        let mean = xs.iter().sum::<f64>() / 1000.0;
        assert!((h.mean().expect("mean") - mean).abs() < 1e-15);
    }

    #[test]
    fn empty_odd_and_huge_values() {
        let mut h = LatencyHistogram::new();
        assert_eq!(h.quantile(0.5), None);
        assert_eq!(h.max(), None);
        h.record(-1.0);
        h.record(f64::NAN);
        h.record(1e6);
        assert_eq!(h.count(), 3);
        assert_eq!(h.saturated(), 2, "NaN and 1e6 s are saturated");
        // -1 s counts as 0: the first bucket's midpoint.
        assert_eq!(h.quantile(0.0), Some(0.5e-6));
        let mut g = LatencyHistogram::new();
        g.record(0.002);
        g.merge(&h);
        assert_eq!(g.count(), 4);
        assert_eq!(g.max(), Some(1e6));
    }
}
