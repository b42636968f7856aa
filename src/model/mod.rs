//! Model blocks as graph builders, and their weights.

pub mod action_head;
pub mod dit;
pub mod weights;
