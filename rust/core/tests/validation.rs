//! Bad scenarios give errors that name the field and the value.

use formation_core::{scenario::builtin, Error, Scenario};
use serde_json::{json, Value};

fn base() -> Value {
    serde_json::from_str(builtin::text("paper_fig1_v0").unwrap()).unwrap()
}

fn err(v: Value) -> String {
    match Scenario::from_json(&v.to_string()) {
        Ok(_) => panic!("accepted: {v}"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn malformed_json_names_the_place() {
    let e = Scenario::from_json("{\"name\": \"x\",").unwrap_err();
    assert!(matches!(e, Error::Parse { .. }), "{e:?}");
}

#[test]
fn unknown_field_is_an_error_with_its_path() {
    let mut v = base();
    v["gains"]["c_q"] = json!(1.0);
    let e = err(v);
    assert!(e.starts_with("gains") && e.contains("c_q"), "{e}");
}

#[test]
fn wrong_array_length_names_the_field() {
    let mut v = base();
    v["agents"][1]["position"] = json!([1.0, 2.0, 3.0]);
    let e = err(v);
    assert!(e.contains("agents[1].position"), "{e}");
    let mut v = base();
    v["formation"]["offsets"] = json!([[0, 0], [0, 3]]);
    let e = err(v);
    assert!(e.contains("formation.offsets") && e.contains("expected 3") && e.contains("got 2"), "{e}");
}

#[test]
fn non_positive_radius_and_gain() {
    let mut v = base();
    v["obstacles"][1]["radius"] = json!(-0.5);
    assert!(err(v).contains("obstacles[1].radius: must be > 0, got -0.5"));
    let mut v = base();
    v["gains"]["c_zeta"] = json!(0);
    assert!(err(v).contains("gains.c_zeta: must be > 0, got 0"));
}

#[test]
fn agent_inside_obstacle_names_both() {
    let mut v = base();
    v["agents"][2]["position"] = json!([1.2, 4.1]);
    let e = err(v);
    assert!(e.contains("agents[2].position") && e.contains("agent 2") && e.contains("obstacles[1]"), "{e}");
}

#[test]
fn t_final_must_be_a_multiple_of_dt() {
    let mut v = base();
    v["sim"]["t_final"] = json!(1.005);
    v["sim"]["dt"] = json!(0.01);
    assert!(err(v).contains("sim.t_final"));
}

#[test]
fn coordinates_beyond_the_documented_bound_are_refused_not_overflowed() {
    let mut spec = builtin::load("paper_fig1_v0").unwrap().spec().clone();
    spec.agents[0].position = [1e308, 0.0];
    let e = Scenario::new(spec).unwrap_err().to_string();
    assert_eq!(e, "agents[0].position[0]: must be within +-1e6, got 1e308");
    let mut spec = builtin::load("paper_fig1_v0").unwrap().spec().clone();
    spec.obstacles[0].radius = 1e300;
    let e = Scenario::new(spec).unwrap_err().to_string();
    assert!(e.starts_with("obstacles[0].radius: must be <= 1e6"), "{e}");
}
