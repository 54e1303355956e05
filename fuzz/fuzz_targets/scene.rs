//! A scene file (TOML, or JSON when the first byte is odd) as `--world FILE` loads it: any text
//! must be refused naming what is wrong, or give a world the simulator can fly in.
#![no_main]

use libfuzzer_sys::fuzz_target;

fn dir() -> &'static std::path::Path {
    static DIR: std::sync::OnceLock<tempfile::TempDir> = std::sync::OnceLock::new();
    DIR.get_or_init(|| tempfile::tempdir_in("/dev/shm").or_else(|_| tempfile::tempdir()).unwrap()).path()
}

fuzz_target!(|data: &[u8]| {
    let Some((&mode, text)) = data.split_first() else { return };
    let path = dir().join(if mode & 1 == 1 { "scene.json" } else { "scene.toml" });
    std::fs::write(&path, text).unwrap();
    if let Ok(world) = sim::world::World::load(&path) {
        // A loaded world renders and steps.
        let mut env = sim::env::Env::new(std::sync::Arc::new(world), sim::env::EnvConfig::default());
        std::hint::black_box(env.reset(u64::from(mode)));
        std::hint::black_box(env.step(&[0.5, 0.0, 0.0]));
    }
});
