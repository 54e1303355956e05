//! The cluster file (`deploy/td3fd.toml`'s format) as every service reads it: any text must be
//! refused naming what is wrong, or give each section's flags, which the service's command line
//! then parses or refuses (clap errors, never a panic), and a training configuration that
//! validates.
#![no_main]

use std::ffi::OsString;

use clap::{CommandFactory, Parser};
use libfuzzer_sys::fuzz_target;
use service_runtime::config::{ClusterConfig, with_section};

#[derive(Debug, Parser)]
struct Replay {
    #[command(flatten)]
    args: replay_server::cli::Args,
}

#[derive(Debug, Parser)]
struct Actor {
    #[command(flatten)]
    args: actor::cli::Args,
}

#[derive(Debug, Parser)]
struct Learner {
    #[command(flatten)]
    args: learner::cli::Args,
}

fn flags<P: Parser + CommandFactory>(config: &ClusterConfig, section: &str) {
    let command = P::command();
    if let Ok(args) = with_section(&command, vec![OsString::from("fuzz")], 1, section, &config.section(section), config.shown()) {
        let _ = P::try_parse_from(args);
    }
}

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else { return };
    let Ok(config) = ClusterConfig::parse(text, "fuzz.toml") else { return };
    flags::<Replay>(&config, replay_server::cli::CONFIG_SECTION);
    flags::<Actor>(&config, actor::cli::CONFIG_SECTION);
    flags::<Learner>(&config, "learner");
    if let Ok(train) = learner::config::TrainConfig::from_section(config.section("learner"), &[], "fuzz.toml [learner]") {
        train.validate().expect("a configuration from_section accepted validates");
    }
});
