//! Benchmark one config: a training step (forward + backward + Adam) at the config's batch and
//! patch size, and inference time per megapixel, with peak memory. One config per process so
//! that the peak resident memory belongs to it.
//!
//! `cargo run --release --example bench -- CONFIG [--set k=v ...] [--infer-size PX]`
//! `cargo run --release --example bench -- --unet WIDTH [--batch B --size PX --cin C]`: the U-Net alone.
//! Any of them with `--backend cpu|ndarray|wgpu|tch|cuda` (default cpu = burn-flex; the others need their feature)
//! and `--precision fp32|bf16` (default fp32; bf16 needs AMX-BF16 or AVX512-BF16, else fp32 with a notice).
//!
//! GFLOP/s count the convolutions only (decompdn::model::flops), a training step as 3x the
//! forward. The FP32 peak is measured: every thread runs a register-only FMA loop at once
//! (`shared/peak.rs`), so it holds for a Xeon's two 512-bit FMA units per core and a Zen 4's one.
use burn::optim::GradientsParams;
use burn::prelude::*;
use decompdn::config::{Config, MethodKind};
use decompdn::data::inputs::Render;
use decompdn::io::channels::Buffer;
use decompdn::io::frame::Frame;
use decompdn::model::Denoiser;
use std::time::Instant;

#[path = "shared/peak.rs"]
mod peak;

fn synthetic(w: usize, h: usize, spp: Option<usize>, seed: u64) -> Render {
    let mut rng = decompdn::rng::Rng::new(seed);
    let mut frame = |w: usize| {
        let mut f = Frame::new(w, h);
        for b in Buffer::ALL {
            f.buffers.insert(b, (0..b.channels() * w * h).map(|_| rng.f32()).collect());
        }
        f
    };
    let pixels = frame(w);
    let samples = spp.map(|s| (0..s).map(|_| frame(w)).collect());
    Render::new(pixels, samples)
}

/// `--backend cpu|ndarray|wgpu|tch|cuda` anywhere on the command line (default cpu = burn-flex).
fn bench_device() -> anyhow::Result<Device> {
    use clap::ValueEnum;
    let args: Vec<String> = std::env::args().collect();
    let choice = match args.iter().position(|a| a == "--backend") {
        Some(i) => {
            let name = args.get(i + 1).map(String::as_str).unwrap_or("");
            decompdn::backend::BackendChoice::from_str(name, true)
                .map_err(|_| anyhow::anyhow!("--backend {name}: expected cpu, ndarray, wgpu, tch or cuda"))?
        }
        None => decompdn::backend::BackendChoice::Cpu,
    };
    eprintln!("backend: {choice:?}");
    decompdn::backend::device(choice)
}

/// Whether to run again (warm-up runs record nothing): at least `min` timed runs, then more until
/// 3 s are timed or there are `cap` (the same rule as scripts/torch_twin.py). The median counts.
fn more(timed: &[f64], min: usize, cap: usize) -> bool {
    timed.len() < min || (timed.len() < cap && timed.iter().sum::<f64>() < 3.0)
}

/// Minor page faults of this process so far (`/proc/self/stat`, field 10; 0 where unavailable).
/// Fresh pages cost a kernel zero-fill each, so faults per step show whether memory is reused.
fn minor_faults() -> u64 {
    std::fs::read_to_string("/proc/self/stat")
        .ok()
        .and_then(|s| {
            // Fields after the parenthesised command name, which may itself contain spaces.
            let rest = s.rsplit_once(')')?.1.to_string();
            rest.split_whitespace().nth(7).and_then(|v| v.parse().ok())
        })
        .unwrap_or(0)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

/// The FP32 peak of this machine's threads (measured: `shared/peak.rs`), and the clock that
/// /proc/cpuinfo reports (for reference only: turbo clocks differ).
fn peak_gflops() -> (f64, f64) {
    let mhz = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("cpu MHz"))
                .and_then(|l| l.split(':').nth(1))
                .and_then(|v| v.trim().parse::<f64>().ok())
        })
        .unwrap_or(f64::NAN);
    (peak::fp32_all_cores().unwrap_or(f64::NAN), mhz)
}

fn bench_unet(args: &[String]) -> anyhow::Result<()> {
    let get = |name: &str, default: usize| {
        args.iter()
            .position(|a| a == name)
            .and_then(|i| args.get(i + 1))
            .and_then(|v| v.parse().ok())
            .unwrap_or(default)
    };
    let (w, b, px, cin) = (get("--unet", 64), get("--batch", 4), get("--size", 128), get("--cin", 64));
    let dev = bench_device()?;
    let ad = dev.clone().autodiff();
    let flops = decompdn::model::flops::unet(cin, w, px, b);
    let run = |device: &Device, backward: bool| -> f64 {
        let net = decompdn::model::blocks::UNet::new(cin, w, device);
        let x: Tensor<4> = Tensor::ones([b, cin, px, px], device);
        let mut t = Vec::new();
        for it in 0.. {
            if !more(&t, 5, 40) {
                break;
            }
            let s = Instant::now();
            let out = net.forward(x.clone()).full;
            if backward {
                let _g = out.sum().backward();
            } else {
                let _: f32 = out.sum().into_scalar();
            }
            if it >= 2 {
                t.push(s.elapsed().as_secs_f64());
            }
        }
        median(t)
    };
    let (f, fb) = (run(&dev, false), run(&ad, true));
    let (peak, mhz) = peak_gflops();
    println!(
        "U-Net {w}/{}/{} on {b}x{cin}x{px}x{px}: {:.1} GFLOP forward; forward {f:.3} s ({:.1} GFLOP/s, {:.0}% of peak), forward+backward {fb:.3} s ({:.1} GFLOP/s); peak {peak:.0} GFLOP/s at {mhz:.0} MHz; peak RSS {:.0} MiB",
        2 * w,
        4 * w,
        flops / 1e9,
        flops / f / 1e9,
        100.0 * flops / f / 1e9 / peak,
        3.0 * flops / fb / 1e9,
        decompdn::infer::denoise::peak_memory_mib().unwrap_or(f64::NAN)
    );
    Ok(())
}

/// Where the time of a KPAL-C inference goes: the U-Net backbone vs the kernel application.
/// `bench --split-kpal WIDTH SIZE`
fn split_kpal(args: &[String]) -> anyhow::Result<()> {
    let i = args.iter().position(|a| a == "--split-kpal").unwrap();
    let w: usize = args.get(i + 1).and_then(|v| v.parse().ok()).unwrap_or(12);
    let px: usize = args.get(i + 2).and_then(|v| v.parse().ok()).unwrap_or(256);
    let dev = bench_device()?;
    let time = |f: &dyn Fn()| {
        let mut t = Vec::new();
        for it in 0..5 {
            let s = Instant::now();
            f();
            if it >= 1 {
                t.push(s.elapsed().as_secs_f64());
            }
        }
        median(t)
    };
    let net = decompdn::model::blocks::UNet::new(3 + w, w, &dev);
    let x: Tensor<4> = Tensor::ones([1, 3 + w, px, px], &dev);
    let t_unet = time(&|| {
        let _: f32 = net.forward(x.clone()).full.sum().into_scalar();
    });
    let img: Tensor<4> = Tensor::ones([1, 3, px, px], &dev);
    let k: Tensor<4> = Tensor::ones([1, 25, px, px], &dev).div_scalar(25.0);
    let t_apply = time(&|| {
        let _: f32 = decompdn::model::kernels::apply_kernels(img.clone(), k.clone(), 5)
            .sum()
            .into_scalar();
    });
    let den = decompdn::model::kpal::KpalDenoiser::new(w, w, 5, 3, &dev);
    let f: Tensor<4> = Tensor::ones([1, w, px, px], &dev);
    let t_den = time(&|| {
        let _: f32 = den.forward(img.clone(), f.clone()).output.sum().into_scalar();
    });
    println!(
        "width {w}, {px}x{px}: U-Net backbone {t_unet:.3} s ({:.1} GFLOP/s), one 5x5 kernel application {t_apply:.3} s, whole KPAL denoiser {t_den:.3} s",
        decompdn::model::flops::unet(3 + w, w, px, 1) / t_unet / 1e9
    );
    Ok(())
}

/// `--precision fp32|bf16` anywhere on the command line (default fp32): selected for the process.
fn bench_precision(args: &[String]) -> anyhow::Result<()> {
    use decompdn::config::Precision;
    let requested = match args.iter().position(|a| a == "--precision") {
        None => Precision::Fp32,
        Some(i) => match args.get(i + 1).map(String::as_str) {
            Some("fp32") => Precision::Fp32,
            Some("bf16") => Precision::Bf16,
            other => anyhow::bail!("--precision {}: expected fp32 or bf16", other.unwrap_or("(missing)")),
        },
    };
    let (used, notice) = decompdn::ops::precision::select(requested);
    if let Some(n) = notice {
        eprintln!("{n}");
    }
    match used {
        Precision::Bf16 => eprintln!("precision: bf16 on {}", decompdn::ops::precision::bf16_unit_name()),
        Precision::Fp32 => eprintln!("precision: fp32"),
    }
    Ok(())
}

fn main() -> anyhow::Result<()> {
    decompdn::keep_freed_memory();
    // As `decompdn` itself runs its commands.
    decompdn::pool::run_on_pool(bench)
}

/// The command lines `bench` takes (the module doc has what each measures).
const USAGE: &str = "usage: bench CONFIG [--set k=v ...] [--infer-size PX]
       bench --unet WIDTH [--batch B --size PX --cin C]
       bench --split-kpal WIDTH SIZE
  any of them with --backend cpu|ndarray|wgpu|tch|cuda and --precision fp32|bf16";

fn bench() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.is_empty() || args.iter().any(|a| a == "--help" || a == "-h") {
        println!("{USAGE}");
        return Ok(());
    }
    bench_precision(&args)?;
    if args.iter().any(|a| a == "--unet") {
        return bench_unet(&args);
    }
    if args.iter().any(|a| a == "--split-kpal") {
        return split_kpal(&args);
    }
    let path = &args[0];
    if path.starts_with("--") {
        anyhow::bail!("the first argument is the config file, not {path}\n{USAGE}");
    }
    let mut sets = Vec::new();
    let mut infer = 256;
    let mut i = 1;
    while i < args.len() {
        match args[i].as_str() {
            "--set" | "--infer-size" if i + 1 == args.len() => anyhow::bail!("{} needs a value\n{USAGE}", args[i]),
            "--set" => sets.push(args[i + 1].clone()),
            "--infer-size" => infer = args[i + 1].parse()?,
            "--backend" | "--precision" => {}
            other => anyhow::bail!("unknown argument {other}"),
        }
        i += 2;
    }
    let cfg = Config::load(std::path::Path::new(path), &sets)?;
    let spp = (cfg.model.method == MethodKind::Sld).then_some(cfg.data.spp[0] as usize);
    let dev = bench_device()?;
    let ad = dev.clone().autodiff();
    let mut model = Denoiser::new(&cfg.model, &ad)?;
    let mut optim = decompdn::train::adam::optimizer();
    let p = cfg.train.patch_size;
    let renders: Vec<Render> = (0..cfg.train.batch_size).map(|k| synthetic(p, p, spp, k as u64)).collect();
    let refs: Vec<&Render> = renders.iter().collect();
    let inputs = model.inputs(&refs, &ad)?;
    let target: Tensor<4> = Tensor::ones([cfg.train.batch_size, 3, p, p], &ad);
    let mut times = Vec::new();
    let mut phases = [Vec::new(), Vec::new(), Vec::new()];
    let mut faults = 0;
    for it in 0.. {
        if !more(&times, 5, 40) {
            break;
        }
        let f0 = minor_faults();
        let t = Instant::now();
        let out = model.forward(&inputs);
        let loss = decompdn::model::smape_loss(out.image, target.clone());
        let t_fwd = t.elapsed().as_secs_f64();
        let raw = loss.backward();
        let t_bwd = t.elapsed().as_secs_f64();
        let grads = GradientsParams::from_grads(raw, &model);
        model = optim.step(1e-4, model, grads);
        let _: f32 = model.parts().len() as f32; // keep the step from being optimised away
        if it >= 2 {
            let total = t.elapsed().as_secs_f64();
            times.push(total);
            for (v, x) in phases.iter_mut().zip([t_fwd, t_bwd - t_fwd, total - t_bwd]) {
                v.push(x);
            }
            faults += minor_faults() - f0;
        }
    }
    let faults_per_step = faults / times.len() as u64;
    let [fwd, bwd, opt] = phases.map(median);
    eprintln!(
        "train step phases (medians): forward+loss {fwd:.4} s, backward {bwd:.4} s, gradients+Adam {opt:.4} s; {faults_per_step} page faults per step"
    );
    let step = median(times);
    let model = model.valid();
    let big = synthetic(infer, infer, spp, 99);
    let mut itimes = Vec::new();
    let mut ifaults = 0;
    for it in 0.. {
        if !more(&itimes, 3, 20) {
            break;
        }
        let f0 = minor_faults();
        let t = Instant::now();
        let d = decompdn::infer::denoise_frame(&model, &big, &dev, None)?;
        std::hint::black_box(d.image[0]);
        if it >= 1 {
            itimes.push(t.elapsed().as_secs_f64());
            ifaults += minor_faults() - f0;
        }
    }
    eprintln!("inference: {} page faults per frame", ifaults / itimes.len() as u64);
    let inf = median(itimes);
    let mp = (infer * infer) as f64 / 1e6;
    let s_count = spp.unwrap_or(1);
    let train_flops = 3.0 * decompdn::model::flops::model_forward(&cfg.model, cfg.train.batch_size, p, s_count)?;
    let infer_flops = decompdn::model::flops::model_forward(&cfg.model, 1, infer, s_count)?;
    let (peak, _) = peak_gflops();
    println!(
        "{} ({}): train step {:.3} s ({:.1} GFLOP/s) (batch {}, patch {}{}), inference {:.3} s/MP ({:.1} GFLOP/s, {:.0}% of {:.0} peak) ({}x{}), peak RSS {:.0} MiB",
        cfg.method_name(),
        path,
        step,
        train_flops / step / 1e9,
        cfg.train.batch_size,
        p,
        spp.map(|s| format!(", {s} spp")).unwrap_or_default(),
        inf / mp,
        infer_flops / inf / 1e9,
        100.0 * infer_flops / inf / 1e9 / peak,
        peak,
        infer,
        infer,
        decompdn::infer::denoise::peak_memory_mib().unwrap_or(f64::NAN)
    );
    Ok(())
}
