//! Comparing saved configurations with the ones a command asks for.

use serde_json::Value;

/// The leaves in which configuration `b` differs from `a`, as `path: a → b` in key order
/// (objects are compared key by key, anything else as a whole; a key on one side only shows
/// as `absent`).
pub fn differences(a: &Value, b: &Value) -> Vec<String> {
    leaves("", a, b)
}

fn leaves(path: &str, a: &Value, b: &Value) -> Vec<String> {
    match (a, b) {
        (Value::Object(x), Value::Object(y)) => {
            let mut keys: Vec<&String> = x.keys().chain(y.keys()).collect();
            keys.sort();
            keys.dedup();
            keys.into_iter()
                .flat_map(|k| {
                    let p = if path.is_empty() { k.clone() } else { format!("{path}.{k}") };
                    match (x.get(k), y.get(k)) {
                        (Some(u), Some(v)) => leaves(&p, u, v),
                        (u, v) => {
                            let show =
                                |w: Option<&Value>| w.map_or("absent".into(), |w| w.to_string());
                            vec![format!("{p}: {} → {}", show(u), show(v))]
                        }
                    }
                })
                .collect()
        }
        _ if a == b => Vec::new(),
        _ => vec![format!("{path}: {a} → {b}")],
    }
}

#[cfg(test)]
mod tests {
    use super::differences;

    #[test]
    fn differences_name_each_changed_leaf() {
        let a = serde_json::json!({"num_objects": 1, "physics": {"dt": 0.01, "g": -9.8}, "old": 1});
        let b =
            serde_json::json!({"num_objects": 2, "physics": {"dt": 0.01, "g": -9.0}, "new": [1]});
        assert_eq!(
            differences(&a, &b),
            [
                "new: absent → [1]",
                "num_objects: 1 → 2",
                "old: 1 → absent",
                "physics.g: -9.8 → -9.0"
            ]
        );
        assert!(differences(&a, &a).is_empty());
        assert_eq!(differences(&serde_json::json!(1), &serde_json::json!(2)), [": 1 → 2"]);
    }
}
