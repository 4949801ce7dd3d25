//! `omav`: the one command of the flight stack. `omav experiment` runs a scenario in one
//! process, in lockstep, and reports its figures; later subcommands bring up the process set
//! (`up`), run one service (`service`), and the latency, fault and log tools.

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use std::io::BufWriter;
use std::path::{Path, PathBuf};

#[derive(Parser)]
#[command(name = "omav", version, about = "OMAV interaction flight stack")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Run a scenario in-process (plant + flight cores, lockstep) and report its figures.
    Experiment {
        /// Scenario file, e.g. deploy/scenarios/hover.toml.
        scenario: PathBuf,
        /// Seed for noise, wind and model mismatch.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Print exactly one JSON object on stdout.
        #[arg(long)]
        json: bool,
        /// Write every topic to this MCAP file (ROS 2 schemas + CDR).
        #[arg(long)]
        log: Option<PathBuf>,
    },
}

fn git_revision() -> String {
    std::process::Command::new("git")
        .args(["rev-parse", "HEAD"])
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        .unwrap_or_else(|| "unknown".into())
}

fn experiment(scenario: &Path, seed: u64, json: bool, log: Option<&Path>) -> Result<()> {
    let res = omav_experiment::resolve(scenario)?;
    let report = match log {
        None => omav_experiment::run(&res, seed, &mut omav_experiment::NoSink)?,
        Some(p) => {
            let f = std::fs::File::create(p).with_context(|| format!("cannot create {}", p.display()))?;
            let mut mcap = omav_log::McapLog::new(BufWriter::new(f))?;
            for (name, pairs) in omav_experiment::run_metadata(&res, seed, &git_revision()) {
                mcap.metadata(&name, pairs)?;
            }
            let r = omav_experiment::run(&res, seed, &mut mcap)?;
            mcap.finish()?;
            r
        }
    };
    if json {
        println!("{}", serde_json::to_string(&report.to_json())?);
    } else {
        println!("scenario {} seed {}: {:.1} s simulated in {:.3} s ({:.0}x real time)", report.scenario, report.seed, report.duration_s, report.wall_time_s, report.realtime_factor);
        println!("  position error rms {:.4} m (max {:.4} m), attitude error max {:.2} deg", report.position_error_rms_m, report.position_error_max_m, report.attitude_error_max_deg);
        println!("  collisions {}, min altitude {:.3} m, saturated steps {}", report.collisions, report.min_altitude_m, report.saturated_steps);
        if let Some(p) = log {
            println!("  log: {}", p.display());
        }
    }
    Ok(())
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    let r = match cli.cmd {
        Cmd::Experiment { scenario, seed, json, log } => experiment(&scenario, seed, json, log.as_deref()),
    };
    match r {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            // The chain of causes, without a backtrace: these are user errors, not bugs.
            eprintln!("error: {e:#}");
            std::process::ExitCode::from(2)
        }
    }
}
