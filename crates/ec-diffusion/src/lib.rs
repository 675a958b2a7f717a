//! Diffusion over future entity states and actions (skeleton).
//!
//! Planned (issue "EC-Diffuser", spec `ec-diffuser-spec.md` §2–§5): the cosine schedule, x0
//! prediction, conditioning by inpainting the current state and the goal, the weighted L1
//! loss, DDPM (and DDIM) sampling, the trainer (EMA, gradient accumulation, exact resume) and
//! the MPC policy. Nothing is implemented yet.
