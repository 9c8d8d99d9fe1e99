//! Sets the rpath to libmujoco for the fact binary and its tests (cargo passes fact-mujoco's link
//! arguments to fact-mujoco's own targets only).
fn main() {
    if let Ok(dir) = std::env::var("DEP_MUJOCO_LIB_DIR") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
    }
}
