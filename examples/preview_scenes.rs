//! Render one image of every scene family and write a PNG strip (a look at the generator).
//! `cargo run --release --example preview_scenes -- OUT.png [SIZE] [SPP] [FAMILY,FAMILY...]`
//! (default: every family, the large preset's included, then the held-out one)
use decompdn::io::png::Rgb8;
use decompdn::render::{generate, render_image};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let out = args.get(1).cloned().unwrap_or_else(|| "families.png".into());
    let size: usize = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(96);
    let spp: u32 = args.get(3).map(|s| s.parse()).transpose()?.unwrap_or(256);
    let fams: Vec<String> = match args.get(4) {
        Some(list) => list.split(',').map(str::to_string).collect(),
        None => generate::known_families()
            .into_iter()
            .chain([generate::HELD_OUT])
            .map(str::to_string)
            .collect(),
    };
    let rows = 3;
    let mut strip = Rgb8::new(size * fams.len(), size * rows, [0, 0, 0]);
    let t = std::time::Instant::now();
    for (i, fam) in fams.iter().enumerate() {
        for r in 0..rows {
            let scene = generate::generate(fam, 1000 + r as u64 * 7 + i as u64);
            let (f, _) = render_image(&scene, size, size, spp, 1, false);
            strip.blit(&Rgb8::from_linear(f.color(), size, size), i * size, r * size);
        }
    }
    let paths = (fams.len() * rows * size * size) as f64 * spp as f64;
    println!(
        "{} paths in {:.2} s: {:.2} M paths/s",
        paths,
        t.elapsed().as_secs_f64(),
        paths / t.elapsed().as_secs_f64() / 1e6
    );
    strip.save(std::path::Path::new(&out))
}
