//! libtorch is linked, found at run time without LD_LIBRARY_PATH, and computes.
#![allow(clippy::unwrap_used)] // helpers outside #[test] fns unwrap too

use tch::{Device, Kind, Tensor};

#[test]
fn matmul_on_cpu() {
    let a = Tensor::from_slice(&[1.0f32, 2.0, 3.0, 4.0]).reshape([2, 2]);
    let b = Tensor::from_slice(&[5.0f32, 6.0, 7.0, 8.0]).reshape([2, 2]);
    let c = a.matmul(&b).to_device(Device::Cpu).to_kind(Kind::Float);
    let v: Vec<f32> = Vec::<f32>::try_from(c.flatten(0, -1)).unwrap();
    assert_eq!(v, vec![19.0, 22.0, 43.0, 50.0]);
}
