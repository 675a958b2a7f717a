//! placeholder
pub struct KitchenBatch;
