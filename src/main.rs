use clap::Parser;

fn main() {
    decompdn::keep_freed_memory();
    let cli = decompdn::cli::Cli::parse();
    if let Err(e) = decompdn::pool::run_on_pool(|| decompdn::cli::run(cli)) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
