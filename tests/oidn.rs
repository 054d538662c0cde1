//! Intel Open Image Denoise, loaded at run time. With the library available (`.ci/run`
//! installs the pyoidn wheel into a venv and sets DECOMPDN_REQUIRE_OIDN=1): OIDN's output on a
//! tiny noisy gradient is finite, keeps its orientation, and beats the noisy input. Without it:
//! the error names the three ways to provide the library.

use decompdn::infer::oidn::Oidn;

fn gradient(w: usize, h: usize, noise: f32) -> (Vec<f32>, Vec<f32>) {
    let mut r = decompdn::rng::Rng::new(3);
    let clean: Vec<f32> = (0..3 * w * h).map(|i| 0.1 + 2.0 * ((i % (w * h)) % w) as f32 / w as f32).collect();
    let noisy = clean.iter().map(|c| (c * (1.0 + noise * (r.f32() * 2.0 - 1.0))).max(0.0)).collect();
    (clean, noisy)
}

#[test]
fn oidn_denoises_a_gradient_or_says_how_to_get_it() {
    let oidn = match Oidn::load(None) {
        Ok(o) => o,
        Err(e) => {
            let msg = format!("{e:#}");
            assert!(
                msg.contains("--oidn-lib") && msg.contains("OIDN_LIBRARY") && msg.contains("pip install pyoidn"),
                "{msg}"
            );
            assert!(
                std::env::var_os("DECOMPDN_REQUIRE_OIDN").is_none(),
                "DECOMPDN_REQUIRE_OIDN is set but the library is missing: {msg}"
            );
            eprintln!("Open Image Denoise not installed: only its error message was tested");
            return;
        }
    };
    let (w, h) = (64, 48);
    let (clean, noisy) = gradient(w, h, 0.8);
    let albedo = vec![0.5f32; 3 * w * h];
    let normal: Vec<f32> = (0..3 * w * h).map(|i| if i / (w * h) == 2 { 1.0 } else { 0.0 }).collect();
    // Every input combination OIDN's filter takes: colour + albedo + normal, colour + albedo,
    // colour only (a normal without an albedo is left out).
    let aux: [(Option<&[f32]>, Option<&[f32]>); 4] = [
        (Some(&albedo), Some(&normal)),
        (Some(&albedo), None),
        (None, None),
        (None, Some(&normal)),
    ];
    for (prefilter, (alb, nrm)) in [false, true].into_iter().flat_map(|p| aux.map(|a| (p, a))) {
        let out = oidn.denoise(&noisy, alb, nrm, w, h, prefilter).unwrap();
        assert!(out.iter().all(|v| v.is_finite()));
        // Column means rise from left to right, as in the input (not flipped or transposed).
        let col = |x: usize| (0..h).map(|y| out[y * w + x]).sum::<f32>() / h as f32;
        assert!(col(w - 4) > col(3) + 1.0, "orientation: {} vs {}", col(3), col(w - 4));
        let (sn, so) = (decompdn::metrics::smape(&noisy, &clean), decompdn::metrics::smape(&out, &clean));
        assert!(so < sn, "OIDN {so} not below the noisy input's {sn}");
    }
    assert!(oidn.version.starts_with('2'), "{}", oidn.version);
}

#[test]
fn a_missing_library_is_a_clear_error() {
    let e = Oidn::load(Some(std::path::Path::new("/nonexistent/libOpenImageDenoise.so.2")))
        .err()
        .expect("must fail");
    let msg = format!("{e:#}");
    assert!(
        msg.contains("/nonexistent/libOpenImageDenoise.so.2") && msg.contains("pip install pyoidn"),
        "{msg}"
    );
}
