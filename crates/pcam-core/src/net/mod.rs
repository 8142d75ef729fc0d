//! The network layer: the state-dict layout ([`state_dict`]) and the weights ([`weights`]),
//! the FKAConv point convolution ([`fkaconv`]), the network ([`network`]), the cross-attention
//! and combined matching ([`attention`]), the products ([`gemm`]), and under them the kernels
//! (`kernels`): each kernel family's portable body beside its hand-written ISA versions.
//! Built on [`crate::geometry`]; nothing here knows of the pipeline above.

pub mod attention;
pub mod fkaconv;
pub mod gemm;
pub(crate) mod kernels;
pub mod network;
#[cfg(feature = "onnx")]
pub mod onnx;
pub mod state_dict;
pub mod weights;
