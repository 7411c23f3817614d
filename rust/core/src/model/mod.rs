//! The paper's plant and laws, pure functions of the state: formation (3), (4), group
//! stabilisation (5)-(7), dynamic obstacle avoidance (8)-(11), the closed loop (1), (2), the
//! formation graph, and the CBF-QP safety filter used by the shield and `nominal_cbf`.

pub mod avoidance;
pub mod dynamics;
pub mod formation;
pub mod graph;
pub mod group;
pub mod shield;
