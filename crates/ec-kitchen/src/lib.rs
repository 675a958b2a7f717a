//! A FrankaKitchen-style environment in rapier3d (skeleton).
//!
//! Planned (issue "ec-kitchen"): a counter with a microwave, hinge and slide cabinets, burner
//! knobs, a light switch and a kettle, a 7-DoF Panda multibody with joint-velocity actions, the
//! 7 subtasks with the original's success test, and a scripted expert. Nothing is implemented
//! yet.
