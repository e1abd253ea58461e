//! Nearest-rank quantiles, as every report of the system (status, review, benches) computes them.

/// The `q` quantile (`q` in [0, 1]) of ascending `sorted` values by nearest rank: the smallest
/// value with at least `q` of the sample at or below it. `None` for an empty sample.
pub fn nearest_rank<T: Copy>(sorted: &[T], q: f64) -> Option<T> {
    if sorted.is_empty() {
        return None;
    }
    let rank = (q * sorted.len() as f64).ceil() as usize;
    Some(sorted[rank.clamp(1, sorted.len()) - 1])
}

/// Quantiles `qs` of unsorted `samples` in one sort; `None` for an empty sample.
pub fn quantiles<T: Copy + PartialOrd>(samples: &[T], qs: &[f64]) -> Option<Vec<T>> {
    let mut sorted = samples.to_vec();
    sorted.sort_by(|a, b| a.partial_cmp(b).unwrap_or(std::cmp::Ordering::Equal));
    qs.iter().map(|&q| nearest_rank(&sorted, q)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_rank_of_one_to_ten() {
        let v: Vec<u64> = (1..=10).collect();
        assert_eq!(nearest_rank(&v, 0.0), Some(1));
        assert_eq!(nearest_rank(&v, 0.5), Some(5));
        assert_eq!(nearest_rank(&v, 0.95), Some(10));
        assert_eq!(nearest_rank(&v, 0.91), Some(10));
        assert_eq!(nearest_rank(&v, 0.9), Some(9));
        assert_eq!(nearest_rank(&v, 1.0), Some(10));
        assert_eq!(nearest_rank::<u64>(&[], 0.5), None);
    }

    #[test]
    fn quantiles_sort_first() {
        assert_eq!(
            quantiles(&[3.0f64, 1.0, 2.0, 4.0], &[0.5, 1.0]),
            Some(vec![2.0, 4.0])
        );
        assert_eq!(quantiles::<f64>(&[], &[0.5]), None);
    }
}
