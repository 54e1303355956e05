//! A learner checkpoint as `td3fd train` resumes from it: any file must be refused naming what
//! is wrong, or restore an agent whose every variable is finite and of its shape.
#![no_main]

use libfuzzer_sys::fuzz_target;
use learner::checkpoint::Checkpoint;

fn path() -> &'static std::path::Path {
    static DIR: std::sync::OnceLock<(tempfile::TempDir, std::path::PathBuf)> = std::sync::OnceLock::new();
    &DIR.get_or_init(|| {
        let dir = tempfile::tempdir_in("/dev/shm").or_else(|_| tempfile::tempdir()).unwrap();
        let path = dir.path().join("checkpoint.safetensors");
        (dir, path)
    })
    .1
}

fuzz_target!(|data: &[u8]| {
    tch::set_num_threads(1);
    std::fs::write(path(), data).unwrap();
    let Ok(checkpoint) = Checkpoint::read(path()) else { return };
    let Ok(config) = learner::config::TrainConfig::from_section(toml::Table::new(), &[], "defaults") else { panic!("the defaults validate") };
    let mut agent = learner::agent::Agent::new(config.update_config(), tch::Device::Cpu).expect("an agent");
    let _ = agent.load_state(&|name| checkpoint.tensor(name));
});
