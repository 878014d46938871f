//! Where tensors live: CUDA when a CUDA libtorch and a GPU are there, else the CPU.

use tch::Device;

/// `Device::cuda_if_available()`: the bootstrap's CPU libtorch always gives `Cpu`; a
/// CUDA torch (`LIBTORCH_USE_PYTORCH=1`) on a GPU machine gives `Cuda(0)`.
pub fn default_device() -> Device {
    Device::cuda_if_available()
}

/// A short description of the compute backend, for `--version` and run configs.
pub fn describe() -> String {
    match default_device() {
        Device::Cuda(i) => format!("cuda:{i} ({} device(s))", tch::Cuda::device_count()),
        _ => format!("cpu ({} thread(s))", tch::get_num_threads()),
    }
}

#[cfg(test)]
mod tests {
    use tch::{Kind, Tensor};

    #[test]
    fn libtorch_links_and_computes() {
        // Guards the bootstrap: libtorch found at build time and through the rpath at run time.
        let a = Tensor::from_slice(&[1.0f64, 2.0, 3.0]).to_device(super::default_device());
        let b = (&a * &a).sum(Kind::Double);
        assert_eq!(b.double_value(&[]), 14.0);
    }
}
