//! build.rs's library search: clear errors when neither MUJOCO_DIR nor pip works.

#[path = "../locate.rs"]
#[allow(dead_code)]
mod locate;

#[test]
fn an_empty_mujoco_dir_names_the_file_and_what_to_do() {
    let dir = std::env::temp_dir().join(format!("fact-mujoco-empty-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let err = locate::from_dir(&dir).unwrap_err();
    assert!(err.contains("MUJOCO_DIR="), "{err}");
    assert!(err.contains(&locate::lib_name()), "{err}");
    assert!(err.contains("pip"), "{err}");
    std::fs::write(dir.join(locate::lib_name()), b"x").unwrap();
    assert_eq!(locate::from_dir(&dir).unwrap(), dir);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_missing_python_says_what_to_install_or_set() {
    let cache = std::env::temp_dir().join(format!("fact-mujoco-cache-{}", std::process::id()));
    let err = locate::fetch("/nonexistent/python3", "x86_64", &cache.join("v")).unwrap_err();
    assert!(err.contains("MUJOCO_DIR"), "{err}");
    assert!(err.contains("python3") || err.contains("pip"), "{err}");
    assert!(
        !cache.join("v").exists(),
        "a failed fetch left a cache behind"
    );
    let _ = std::fs::remove_dir_all(&cache);
}

#[test]
fn unknown_architectures_are_refused_clearly() {
    let err = locate::wheel_for("riscv64").unwrap_err();
    assert!(
        err.contains("riscv64") && err.contains("MUJOCO_DIR"),
        "{err}"
    );
}

#[test]
fn the_pinned_checksum_matches_the_fetched_wheel_name() {
    for (platform, file, sha) in locate::WHEELS {
        assert!(file.contains(locate::VERSION), "{file}");
        assert!(
            file.contains(platform.trim_start_matches("manylinux_2_28_")),
            "{file}"
        );
        assert_eq!(sha.len(), 64);
    }
}
