//! Model blocks as graph builders, and their weights.

pub mod action_head;
pub mod convnext;
pub mod dit;
pub mod fpn;
pub mod layers;
pub mod perception;
pub mod sam;
pub mod tiny_vit;
pub mod vit;
pub mod weights;
