//! The entity-centric AdaLN Transformer denoiser (skeleton).
//!
//! Planned (issue "EC-Diffuser", spec `ec-diffuser-spec.md` §1): tokens for the action and
//! every particle of every view at every horizon step, with no embedding that distinguishes
//! particles within a view (permutation-equivariant), AdaLN blocks as in the original code, and
//! the `paper` (8,089,869 parameters), `paper_large` and `cpu` presets. Nothing is implemented
//! yet.
