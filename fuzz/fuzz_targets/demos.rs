//! A demonstration file (safetensors) as the replay server and `td3fd` load it: any bytes must
//! be refused naming the file and what is wrong, or give transitions that are all valid.
#![no_main]

use libfuzzer_sys::fuzz_target;

fn path() -> &'static std::path::Path {
    static DIR: std::sync::OnceLock<(tempfile::TempDir, std::path::PathBuf)> = std::sync::OnceLock::new();
    &DIR.get_or_init(|| {
        let dir = tempfile::tempdir_in("/dev/shm").or_else(|_| tempfile::tempdir()).unwrap();
        let path = dir.path().join("demos.safetensors");
        (dir, path)
    })
    .1
}

fuzz_target!(|data: &[u8]| {
    std::fs::write(path(), data).unwrap();
    if let Ok(demos) = sim::demos::Demonstrations::load(path()) {
        assert_eq!(demos.transitions.len(), demos.episode.len());
        for t in &demos.transitions {
            sim::validate_fields(&t.observation.state, &t.action, t.reward, &t.next_observation.state, t.terminated, t.truncated).expect("loaded transitions are valid");
        }
    }
});
