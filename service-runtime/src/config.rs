//! The cluster's one configuration file: a TOML file with a section per service, which `td3fd
//! train`, compose and Kubernetes all hand to every process (`--config FILE` or `TD3FD_CONFIG`).
//!
//! ```toml
//! [replay]    # the replay server's flags, by their long names (buffer_size = --buffer-size)
//! [learner]   # the learner's training configuration (learner::config::TrainConfig)
//! [actor]     # the actors' flags (envs, world, action_noise_sigma, crash_penalty, …)
//! ```
//!
//! Each service reads its own section and nothing else; a key its service does not have is an
//! error naming the section and the key (as is any other section). What a process is told
//! directly wins: its flags, then its environment variables, then its section, then the
//! defaults. For the flag-configured services (replay server, actor) [`service_args`] puts the
//! section's keys in front of the command line as the flags they name, except those the command
//! line or the environment already give.

use std::ffi::OsString;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};

/// The sections a cluster file may have.
pub const SECTIONS: [&str; 3] = ["replay", "learner", "actor"];
/// The environment variable that names the cluster file when `--config` does not.
pub const CONFIG_ENV: &str = "TD3FD_CONFIG";

/// A cluster configuration file, checked to hold only known sections.
#[derive(Debug, Clone)]
pub struct ClusterConfig {
    shown: String,
    sections: toml::Table,
}

impl ClusterConfig {
    /// Reads and checks `path`.
    pub fn read(path: &Path) -> Result<ClusterConfig> {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading the cluster configuration {}", path.display()))?;
        ClusterConfig::parse(&text, &path.display().to_string())
    }

    /// Parses `text` (shown as `shown` in errors).
    pub fn parse(text: &str, shown: &str) -> Result<ClusterConfig> {
        let sections: toml::Table = text.parse().with_context(|| format!("{shown} is not valid TOML"))?;
        for (name, value) in &sections {
            if !SECTIONS.contains(&name.as_str()) {
                bail!("{shown}: unknown section or top-level key `{name}` (sections: [{}])", SECTIONS.join("], ["));
            }
            if !value.is_table() {
                bail!("{shown}: `{name}` must be a section ([{name}]), not a value");
            }
        }
        Ok(ClusterConfig { shown: shown.to_owned(), sections })
    }

    /// Section `name` (empty when the file has none).
    pub fn section(&self, name: &str) -> toml::Table {
        debug_assert!(SECTIONS.contains(&name), "unknown section {name}");
        self.sections.get(name).and_then(toml::Value::as_table).cloned().unwrap_or_default()
    }

    /// How errors name the file.
    pub fn shown(&self) -> &str {
        &self.shown
    }

    /// Sets `key` of section `name` (creating the section).
    pub fn set(&mut self, name: &str, key: &str, value: toml::Value) {
        let section = self.sections.entry(name).or_insert_with(|| toml::Value::Table(toml::Table::new()));
        if let Some(table) = section.as_table_mut() {
            table.insert(key.to_owned(), value);
        }
    }

    /// The file as TOML text.
    pub fn to_toml(&self) -> String {
        toml::to_string(&self.sections).expect("a TOML table serialises")
    }
}

/// The cluster file `args` name with `--config FILE` or `--config=FILE`, else the one
/// [`CONFIG_ENV`] names (an empty value: none).
pub fn config_path(args: &[OsString]) -> Option<PathBuf> {
    let mut it = args.iter();
    while let Some(arg) = it.next() {
        let text = arg.to_string_lossy();
        if text == "--config" {
            return it.next().map(PathBuf::from);
        }
        if let Some(path) = text.strip_prefix("--config=") {
            return Some(PathBuf::from(path));
        }
        if text == "--" {
            break;
        }
    }
    std::env::var_os(CONFIG_ENV).filter(|v| !v.is_empty()).map(PathBuf::from)
}

/// A TOML value as a command-line value.
fn flag_value(value: &toml::Value) -> Option<String> {
    match value {
        toml::Value::String(s) => Some(s.clone()),
        toml::Value::Integer(i) => Some(i.to_string()),
        toml::Value::Float(f) => Some(f.to_string()),
        toml::Value::Boolean(b) => Some(b.to_string()),
        _ => None,
    }
}

/// `args` with the keys of `table` (section `section` of a cluster file) as the flags of
/// `command` they name (`buffer_size` → `--buffer-size VALUE`; a switch, `--flag` when true),
/// inserted at `at` (after the program or subcommand name), except keys whose flag `args[at..]`
/// already gives or whose environment variable is set. A key `command` has no flag for is an
/// error naming it.
pub fn with_section(command: &clap::Command, mut args: Vec<OsString>, at: usize, section: &str, table: &toml::Table, shown: &str) -> Result<Vec<OsString>> {
    let given: Vec<String> = args[at..].iter().map(|a| a.to_string_lossy().into_owned()).collect();
    let mut flags: Vec<OsString> = Vec::new();
    for (key, value) in table {
        let long = key.replace('_', "-");
        let arg = command.get_arguments().find(|a| a.get_long() == Some(long.as_str()) && long != "config");
        let Some(arg) = arg else {
            bail!("{shown} [{section}]: unknown key `{key}` ({} has no --{long} flag)", command.get_name());
        };
        let on_command_line = given.iter().any(|g| *g == format!("--{long}") || g.starts_with(&format!("--{long}=")));
        let in_environment = arg.get_env().is_some_and(|name| std::env::var_os(name).is_some());
        if on_command_line || in_environment {
            continue;
        }
        let takes_no_value = matches!(arg.get_action(), clap::ArgAction::SetTrue | clap::ArgAction::SetFalse);
        let value_optional = arg.get_num_args().is_some_and(|n| n.min_values() == 0);
        match value {
            toml::Value::Boolean(on) if takes_no_value || value_optional => {
                if *on {
                    flags.push(format!("--{long}").into());
                }
            }
            _ if takes_no_value => bail!("{shown} [{section}]: `{key}` is a switch: true or false"),
            other => {
                let text = flag_value(other).with_context(|| format!("{shown} [{section}]: `{key}` must be a string, number or boolean"))?;
                flags.push(format!("--{long}").into());
                flags.push(text.into());
            }
        }
    }
    args.splice(at..at, flags);
    Ok(args)
}

/// `args` of a service configured by flags (`command`), with section `section` of the cluster
/// file they name (`--config` or [`CONFIG_ENV`]) put in as flags by [`with_section`]; `args`
/// unchanged when none is named.
pub fn service_args(command: &clap::Command, args: Vec<OsString>, at: usize, section: &str) -> Result<Vec<OsString>> {
    let Some(path) = config_path(&args[at..]) else {
        return Ok(args);
    };
    let config = ClusterConfig::read(&path)?;
    with_section(command, args, at, section, &config.section(section), config.shown())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, clap::Parser)]
    struct Service {
        #[arg(long)]
        config: Option<PathBuf>,
        #[arg(long, default_value_t = 10)]
        buffer_size: usize,
        #[arg(long, default_value_t = 1.0)]
        samples_per_insert: f64,
        #[arg(long, env = "TD3FD_TEST_CONFIG_NAME", default_value = "none")]
        name: String,
        #[arg(long)]
        pin_demos: bool,
        #[arg(long, num_args = 0..=1, default_missing_value = "default-service")]
        iceoryx2: Option<String>,
    }

    fn parse(file: &str, args: &[&str]) -> Result<Service> {
        use clap::{CommandFactory, Parser};
        let config = ClusterConfig::parse(file, "td3fd.toml")?;
        let args: Vec<OsString> = std::iter::once("service").chain(args.iter().copied()).map(OsString::from).collect();
        let merged = with_section(&Service::command(), args, 1, "replay", &config.section("replay"), config.shown())?;
        Ok(Service::try_parse_from(merged)?)
    }

    #[test]
    fn the_section_sets_flags_and_the_command_line_wins() {
        let file = "[replay]\nbuffer_size = 500\nsamples_per_insert = 2.5\npin_demos = true\niceoryx2 = true\n[actor]\nenvs = 4\n";
        let s = parse(file, &[]).unwrap();
        assert_eq!((s.buffer_size, s.samples_per_insert, s.pin_demos, s.iceoryx2.as_deref()), (500, 2.5, true, Some("default-service")));
        let s = parse(file, &["--buffer-size", "7", "--samples-per-insert=0"]).unwrap();
        assert_eq!((s.buffer_size, s.samples_per_insert), (7, 0.0), "flags win over the file");
        let s = parse("[replay]\npin_demos = false\niceoryx2 = \"td3fd/x\"\n", &[]).unwrap();
        assert_eq!((s.pin_demos, s.iceoryx2.as_deref(), s.buffer_size), (false, Some("td3fd/x"), 10), "missing keys keep their defaults");
    }

    #[test]
    fn unknown_keys_and_sections_are_errors_naming_them() {
        let e = format!("{:#}", parse("[replay]\nbufer_size = 5\n", &[]).unwrap_err());
        assert!(e.contains("[replay]: unknown key `bufer_size`") && e.contains("--bufer-size"), "{e}");
        let e = format!("{:#}", parse("[replay]\nconfig = \"x\"\n", &[]).unwrap_err());
        assert!(e.contains("unknown key `config`"), "{e}");
        let e = format!("{:#}", ClusterConfig::parse("[replay]\n[eval]\nepisodes = 3\n", "td3fd.toml").unwrap_err());
        assert!(e.contains("unknown section or top-level key `eval`"), "{e}");
        let e = format!("{:#}", ClusterConfig::parse("batch_size = 3\n", "td3fd.toml").unwrap_err());
        assert!(e.contains("`batch_size`"), "{e}");
        let e = format!("{:#}", parse("[replay]\npin_demos = 1\n", &[]).unwrap_err());
        assert!(e.contains("`pin_demos` is a switch"), "{e}");
    }

    #[test]
    fn the_config_flag_is_found_in_either_form() {
        let args = |v: &[&str]| v.iter().map(OsString::from).collect::<Vec<_>>();
        assert_eq!(config_path(&args(&["--addr", "x", "--config", "a.toml"])), Some(PathBuf::from("a.toml")));
        assert_eq!(config_path(&args(&["--config=b.toml"])), Some(PathBuf::from("b.toml")));
    }
}
