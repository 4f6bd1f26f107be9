//! libtorch rpath and CUDA registration for this crate's binaries and tests.

fn main() {
    covla_build::link_libtorch();
}
