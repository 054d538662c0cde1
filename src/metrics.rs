//! Image-quality metrics on linear HDR images, one function each. All take `(d, r)` = (denoised,
//! reference) as equally long slices of linear radiance and average over pixels and channels.

/// SMAPE epsilon (NVlabs/layerdenoise, adobe/sbmc, RenderKit/oidn all use 0.01).
pub const SMAPE_EPS: f32 = 0.01;
/// relMSE epsilon in the denominator.
pub const RELMSE_EPS: f32 = 0.01;

/// Symmetric mean absolute percentage error: mean of `|d - r| / (|d| + |r| + 0.01)`.
pub fn smape(d: &[f32], r: &[f32]) -> f64 {
    assert_eq!(d.len(), r.len());
    let s: f64 = d
        .iter()
        .zip(r)
        .map(|(&d, &r)| ((d - r).abs() / (d.abs() + r.abs() + SMAPE_EPS)) as f64)
        .sum();
    s / d.len().max(1) as f64
}

/// Relative mean squared error: mean of `(d - r)^2 / (r^2 + 0.01)`.
pub fn relmse(d: &[f32], r: &[f32]) -> f64 {
    assert_eq!(d.len(), r.len());
    let s: f64 = d
        .iter()
        .zip(r)
        .map(|(&d, &r)| (((d - r) as f64).powi(2)) / ((r as f64).powi(2) + RELMSE_EPS as f64))
        .sum();
    s / d.len().max(1) as f64
}

/// The display transform used by PSNR and previews: Reinhard `x / (1 + x)` then gamma 1/2.2,
/// which maps [0, inf) into [0, 1).
pub fn tonemap(x: f32) -> f32 {
    let x = x.max(0.0);
    (x / (1.0 + x)).powf(1.0 / 2.2)
}

/// PSNR in dB of the tonemapped images (see [`tonemap`]), clamped to \[0,1\], peak 1:
/// `10 log10(1 / mean((tm(d) - tm(r))^2))`. Identical images give +inf.
pub fn psnr(d: &[f32], r: &[f32]) -> f64 {
    assert_eq!(d.len(), r.len());
    let mse: f64 = d
        .iter()
        .zip(r)
        .map(|(&d, &r)| ((tonemap(d).clamp(0.0, 1.0) - tonemap(r).clamp(0.0, 1.0)) as f64).powi(2))
        .sum::<f64>()
        / d.len().max(1) as f64;
    10.0 * (1.0 / mse).log10()
}

/// Mean absolute error: mean of `|d - r|`.
pub fn l1(d: &[f32], r: &[f32]) -> f64 {
    assert_eq!(d.len(), r.len());
    d.iter().zip(r).map(|(&d, &r)| (d - r).abs() as f64).sum::<f64>() / d.len().max(1) as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn smape_by_hand() {
        // |1-3|/(1+3+0.01) = 2/4.01 ; |0-0|/0.01 = 0 ; mean = 0.2493765...
        let v = smape(&[1.0, 0.0], &[3.0, 0.0]);
        assert!((v - (2.0 / 4.01) / 2.0).abs() < 1e-7, "{v}");
        assert_eq!(smape(&[2.0; 4], &[2.0; 4]), 0.0);
    }

    #[test]
    fn relmse_by_hand() {
        // (2-1)^2/(1+0.01) = 0.990099.. ; (0-0.1)^2/(0.01+0.01) = 0.5 ; mean 0.745049..
        let v = relmse(&[2.0, 0.0], &[1.0, 0.1]);
        let want = (1.0 / 1.01 + 0.01 / 0.02) / 2.0;
        assert!((v - want).abs() < 1e-6, "{v} vs {want}");
    }

    #[test]
    fn psnr_by_hand() {
        // tm(1) = 0.5^(1/2.2) = 0.7297..., tm(0) = 0; mse = 0.7297^2 / 2 (one of two differs)
        let t = 0.5f64.powf(1.0 / 2.2);
        let want = 10.0 * (1.0 / (t * t / 2.0)).log10();
        let v = psnr(&[1.0, 0.0], &[0.0, 0.0]);
        assert!((v - want).abs() < 1e-4, "{v} vs {want}");
        assert!(psnr(&[0.3], &[0.3]).is_infinite());
    }

    #[test]
    fn l1_by_hand() {
        assert!((l1(&[1.0, -1.0], &[0.0, 1.0]) - 1.5).abs() < 1e-12);
    }
}
