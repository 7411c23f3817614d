//! Reference controllers for comparisons, selectable by name (`formation-gym bench --controllers`).

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::model::dynamics::{AgentInput, Layout};
use crate::model::formation::u_formation;
use crate::model::group::{centroid, u_group};
use crate::model::shield::cbf_filter;
use crate::scenario::Scenario;
use crate::{Real, Vec2};

/// A controller for every robot.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Controller {
    /// The paper's law, eq. (2), in continuous time.
    Paper,
    /// Eq. (8) applied directly at each agent, uo_i = ualpha_i, without the zeta diffusion of
    /// eq. (10): the alternative the paper argues against (Section III-C).
    PaperNoDiffusion,
    /// The paper's law with c_I = 0: no integral action to cancel the bias zeta leaves (eq. (6)).
    PaperNoIntegral,
    /// Formation + group law (eqs. (3), (6)) as the nominal input, filtered by the CBF-QP of the
    /// env's `cbf` shield (Ames et al. 2017, the paper's ref. [8]), held over each env step.
    NominalCbf,
    /// `nominal_cbf` with the CBF margin at the scenario's R_safe: the CBF-QP keeps every robot
    /// outside the paper's safe annulus (the region where eq. (8) acts).
    NominalCbfRsafe,
    /// u_i = 0: the robots stay where they are.
    Zero,
}

/// Names accepted by [`Controller::from_name`], in the order of the summary tables.
pub const NAMES: [&str; 6] =
    ["paper", "paper_no_diffusion", "paper_no_integral", "nominal_cbf", "nominal_cbf_rsafe", "zero"];

/// CBF settings of `nominal_cbf` (the env's defaults: margin 0.1 m, kappa 20 1/s).
pub const CBF_MARGIN: Real = 0.1;
pub const CBF_KAPPA: Real = 20.0;

impl Controller {
    pub const ALL: [Controller; 6] = [
        Controller::Paper,
        Controller::PaperNoDiffusion,
        Controller::PaperNoIntegral,
        Controller::NominalCbf,
        Controller::NominalCbfRsafe,
        Controller::Zero,
    ];

    pub fn name(self) -> &'static str {
        NAMES[Controller::ALL.iter().position(|b| *b == self).expect("listed")]
    }

    pub fn from_name(name: &str) -> Result<Self> {
        NAMES.iter().position(|n| *n == name).map(|k| Controller::ALL[k]).ok_or_else(|| {
            Error::setting("controller", format!("unknown controller {name:?}; known: {}", NAMES.join(", ")))
        })
    }

    /// The scenario the controller runs on (c_I = 0 for `paper_no_integral`, else unchanged).
    pub fn scenario(self, sc: &Scenario) -> Result<Scenario> {
        if self == Controller::PaperNoIntegral {
            let mut spec = sc.spec().clone();
            spec.gains.c_i = 0.0;
            Scenario::new(spec)
        } else {
            Ok(sc.clone())
        }
    }

    /// Whether the input is recomputed and held at each env step (else it is continuous).
    pub fn held(self) -> bool {
        matches!(self, Controller::NominalCbf | Controller::NominalCbfRsafe | Controller::Zero)
    }

    /// Writes each agent's input for the coming env step at state y.
    pub fn inputs(self, sc: &Scenario, y: &[Real], out: &mut [AgentInput]) {
        match self {
            Controller::Paper | Controller::PaperNoIntegral => out.iter_mut().for_each(|u| *u = AgentInput::Law),
            Controller::PaperNoDiffusion => out.iter_mut().for_each(|u| *u = AgentInput::LawNoDiffusion),
            Controller::Zero => out.iter_mut().for_each(|u| *u = AgentInput::Replace(Vec2::zeros())),
            Controller::NominalCbf | Controller::NominalCbfRsafe => {
                let margin = if self == Controller::NominalCbf { CBF_MARGIN } else { sc.r_safe };
                let l = Layout { n: sc.num_agents() };
                let p = l.p(y);
                let g = &sc.gains;
                let ug = u_group(centroid(p), l.gamma_of(y), sc.goal, g.c_p, g.c_i);
                for (i, u) in out.iter_mut().enumerate() {
                    let nominal = u_formation(i, p, &sc.offsets, &sc.graph, g.c_f) + ug;
                    *u = AgentInput::Replace(cbf_filter(p[i], nominal, &sc.obstacles, margin, CBF_KAPPA).u);
                }
            }
        }
    }
}
