use clap::Parser;

fn main() {
    let cli = decompdn::cli::Cli::parse();
    if let Err(e) = decompdn::cli::run(cli) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
