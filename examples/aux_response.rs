//! How much a trained run's output responds to each auxiliary buffer, and its dead units.
//! `cargo run --release --example aux_response -- RUN NOISY.exr [best|last]`
use decompdn::data::inputs::Render;
use decompdn::run_dir::{Checkpoint, TrainedRun};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let (Some(run), Some(input)) = (args.get(1), args.get(2)) else {
        anyhow::bail!("usage: aux_response RUN NOISY.exr [best|last]");
    };
    let which = if args.get(3).map(String::as_str) == Some("last") {
        Checkpoint::Last
    } else {
        Checkpoint::Best
    };
    let device = decompdn::backend::cpu();
    let run = TrainedRun::open(std::path::Path::new(run), which, &device)?;
    let mut warnings = Vec::new();
    let render = Render::load(std::path::Path::new(input), None, &mut warnings)?;
    for (name, d) in decompdn::train::probe::aux_response(&run.model, &render, &device)? {
        println!("{}: {name} edit moves the output by up to {d:.3e}", run.name);
    }
    if let decompdn::model::Denoiser::Pixel(m) = &run.model {
        let padded = render.pad(decompdn::infer::SIZE_MULTIPLE);
        if let decompdn::model::Inputs::Pixel(b) = run.model.inputs(&[&padded], &device)? {
            for (name, f) in m.dead_units(&b) {
                println!("{}: dead units in {name}: {:.1}%", run.name, f * 100.0);
            }
        }
    }
    Ok(())
}
