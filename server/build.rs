//! Rebuilds the server when a dashboard file or a migration is added, changed or removed: the
//! files of `web/` (`src/api/web.rs`) and of `migrations/` (`sqlx::migrate!`) are embedded in
//! the binary.

fn main() {
    println!("cargo:rerun-if-changed=../web");
    println!("cargo:rerun-if-changed=../migrations");
}
