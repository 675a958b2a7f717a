//! ec-diffusion
