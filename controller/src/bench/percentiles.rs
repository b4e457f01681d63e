//! Percentiles of a latency sample.

/// Summary of a sample in microseconds.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Summary {
    pub samples: usize,
    pub p50_us: f64,
    pub p99_us: f64,
    pub p999_us: f64,
    pub max_us: f64,
    /// Values above 200 µs and above 1 ms.
    #[serde(skip)]
    pub over_200_us: usize,
    #[serde(skip)]
    pub over_1_ms: usize,
}

/// Nearest-rank percentile of sorted nanosecond values, in µs.
fn rank(sorted_ns: &[u64], p: f64) -> f64 {
    if sorted_ns.is_empty() {
        return f64::NAN;
    }
    // The epsilon keeps 99.9% of 1000 at rank 999 despite binary floating point.
    let idx = ((p / 100.0) * sorted_ns.len() as f64 - 1e-9).ceil() as usize;
    sorted_ns[idx.clamp(1, sorted_ns.len()) - 1] as f64 / 1e3
}

pub fn summarise(mut ns: Vec<u64>) -> Summary {
    ns.sort_unstable();
    Summary {
        samples: ns.len(),
        p50_us: rank(&ns, 50.0),
        p99_us: rank(&ns, 99.0),
        p999_us: rank(&ns, 99.9),
        max_us: ns.last().map_or(f64::NAN, |&v| v as f64 / 1e3),
        over_200_us: ns.iter().filter(|&&v| v > 200_000).count(),
        over_1_ms: ns.iter().filter(|&&v| v > 1_000_000).count(),
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn nearest_rank() {
        let s = super::summarise((1..=1000).map(|v| v * 1000).collect());
        assert_eq!(s.p50_us, 500.0);
        assert_eq!(s.p99_us, 990.0);
        assert_eq!(s.p999_us, 999.0);
        assert_eq!(s.max_us, 1000.0);
        assert_eq!((s.over_200_us, s.over_1_ms), (800, 0));
        assert!(super::summarise(vec![]).p50_us.is_nan());
    }
}
