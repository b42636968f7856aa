//! Gives libimitdiff.so the soname `libimitdiff.so`, so that programs record that name (found through their rpath
//! or the loader's path) rather than the path the library had when they were linked, as a library without a soname
//! makes the linker do.
fn main() {
    if std::env::var("CARGO_CFG_TARGET_OS").as_deref() == Ok("linux") {
        println!("cargo:rustc-cdylib-link-arg=-Wl,-soname,libimitdiff.so");
    }
}
