//! `adrl`: the command-line front door of the ADRL training system.

mod render;

use clap::{Parser, Subcommand};

#[derive(Parser, Debug)]
#[command(name = "adrl", version, about = "Multi-view attention actor-critic RL (ADRL, IJCAI 2019) on MuJoCo")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Render every camera of a task to PNG files.
    Render(render::RenderArgs),
}

fn main() {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Render(a) => render::run(a),
    };
    if let Err(e) = result {
        eprintln!("adrl: error: {e:#}");
        std::process::exit(1);
    }
}
