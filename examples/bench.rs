//! Benchmark one config: a training step (forward + backward + Adam) at the config's batch and
//! patch size, and inference time per megapixel, with peak memory. One config per process so
//! that the peak resident memory belongs to it.
//!
//! `cargo run --release --example bench -- CONFIG [--set k=v ...] [--infer-size PX]`
use burn::optim::{AdamConfig, GradientsParams};
use burn::prelude::*;
use decompdn::batch::{to_inputs, Render};
use decompdn::channels::Buffer;
use decompdn::config::{Config, MethodKind};
use decompdn::frame::Frame;
use decompdn::model::Denoiser;
use std::time::Instant;

fn synthetic(w: usize, h: usize, spp: Option<usize>, seed: u64) -> Render {
    let mut rng = decompdn::render::math::Rng::new(seed);
    let mut frame = |w: usize| {
        let mut f = Frame::new(w, h);
        for b in Buffer::ALL {
            f.buffers.insert(b, (0..b.channels() * w * h).map(|_| rng.f32()).collect());
        }
        f
    };
    let pixels = frame(w);
    let samples = spp.map(|s| (0..s).map(|_| frame(w)).collect());
    Render { frame: pixels, samples }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let path = args.first().expect("usage: bench CONFIG [--set k=v ...] [--infer-size PX]");
    let mut sets = Vec::new();
    let mut infer = 256;
    let mut i = 1;
    while i < args.len() {
        match args[i].as_str() {
            "--set" => sets.push(args[i + 1].clone()),
            "--infer-size" => infer = args[i + 1].parse()?,
            other => anyhow::bail!("unknown argument {other}"),
        }
        i += 2;
    }
    let cfg = Config::load(std::path::Path::new(path), &sets)?;
    let spp = (cfg.model.method == MethodKind::Sld).then_some(cfg.data.spp[0] as usize);
    let dev = decompdn::backend::cpu();
    let ad = dev.clone().autodiff();
    let mut model = Denoiser::new(&cfg.model, &ad)?;
    let mut optim = AdamConfig::new().init();
    let p = cfg.train.patch_size;
    let renders: Vec<Render> = (0..cfg.train.batch_size).map(|k| synthetic(p, p, spp, k as u64)).collect();
    let refs: Vec<&Render> = renders.iter().collect();
    let inputs = to_inputs(&refs, cfg.model.user_decomposition, model.is_sample_based(), &ad)?;
    let target: Tensor<4> = Tensor::ones([cfg.train.batch_size, 3, p, p], &ad);
    let mut times = Vec::new();
    for it in 0..7 {
        let t = Instant::now();
        let out = model.forward(&inputs);
        let loss = decompdn::model::smape_loss(out.image, target.clone());
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        model = optim.step(1e-4, model, grads);
        let _: f32 = model.parts().len() as f32; // keep the step from being optimised away
        if it >= 2 {
            times.push(t.elapsed().as_secs_f64());
        }
    }
    let step = median(times);
    let model = model.valid();
    let big = synthetic(infer, infer, spp, 99);
    let mut itimes = Vec::new();
    for it in 0..4 {
        let t = Instant::now();
        let d = decompdn::infer::denoise_frame(&model, &big, cfg.model.user_decomposition, &dev, None)?;
        std::hint::black_box(d.image[0]);
        if it >= 1 {
            itimes.push(t.elapsed().as_secs_f64());
        }
    }
    let inf = median(itimes);
    let mp = (infer * infer) as f64 / 1e6;
    println!(
        "{} ({}): train step {:.3} s (batch {}, patch {}{}), inference {:.3} s/MP ({}x{}), peak RSS {:.0} MiB",
        cfg.method_name(),
        path,
        step,
        cfg.train.batch_size,
        p,
        spp.map(|s| format!(", {s} spp")).unwrap_or_default(),
        inf / mp,
        infer,
        infer,
        decompdn::denoise::peak_memory_mib().unwrap_or(f64::NAN)
    );
    Ok(())
}
