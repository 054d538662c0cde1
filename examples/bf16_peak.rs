//! Register-only throughput of one core's AVX-512 units: `VDPBF16PS` (AVX512-BF16, 2 bf16
//! products per lane, sixteen independent accumulators) against `VFMADD` f32 (eight), no
//! loads. It says whether AVX512-BF16 can beat the f32 kernels on a CPU without AMX: on the
//! project's Xeon it cannot (half the f32 rate), on AMD Zen 4 and Zen 5 it can (twice):
//! docs/benchmarks.md.
//! `cargo run --release --example bf16_peak`.

#[path = "shared/peak.rs"]
mod peak;

fn main() {
    let n = 50_000_000;
    for round in 1..=3 {
        let Some((f32_rate, width)) = peak::fp32_one_core(n) else {
            println!("no AVX2 or AVX-512 FMA on this CPU: nothing to measure");
            return;
        };
        match peak::bf16_one_core(n) {
            Some(b) => println!("round {round}: VDPBF16PS {b:.0} GFLOP/s, f32 {width} VFMADD {f32_rate:.0} GFLOP/s (one core)"),
            None => println!("round {round}: no AVX512-BF16; f32 {width} VFMADD {f32_rate:.0} GFLOP/s (one core)"),
        }
    }
}
