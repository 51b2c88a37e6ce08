//! Rebuilds the server when a dashboard file is added, changed or removed: the files of `web/`
//! are embedded in the binary (`src/api/web.rs`).

fn main() {
    println!("cargo:rerun-if-changed=../web");
}
