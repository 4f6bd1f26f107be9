//! Regenerates `src/gen/` from `proto/`: `cargo run -p covla-net --example codegen --features codegen`.

fn main() -> Result<(), covla_net::codegen::CodegenError> {
    covla_net::codegen::generate(&covla_net::codegen::proto_dir(), &covla_net::codegen::gen_dir())
}
