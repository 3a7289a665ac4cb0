//! What the preprocessing of §4 is, as data both backends take: the Gaussian taps of step 3.

/// The normalised Gaussian taps of §4 step 3 (radius ⌈3σ⌉), index 0 = offset −radius.
pub fn gaussian_taps(sigma: f32) -> Vec<f64> {
    let sigma = sigma as f64;
    let r = (3.0 * sigma).ceil() as isize;
    let raw: Vec<f64> = (-r..=r)
        .map(|i| (-((i * i) as f64) / (2.0 * sigma * sigma)).exp())
        .collect();
    let total: f64 = raw.iter().sum();
    raw.into_iter().map(|w| w / total).collect()
}

#[cfg(test)]
mod tests {
    #[test]
    fn taps_sum_to_one_and_span_three_sigma() {
        let taps = super::gaussian_taps(1.5);
        assert_eq!(taps.len(), 2 * 5 + 1);
        assert!((taps.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        assert_eq!(taps[0], taps[10]);
    }
}
