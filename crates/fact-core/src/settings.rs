//! Comparing recorded settings with the ones a resumed job is given.

/// `field old (<new_label>: new)` for every leaf where two JSON values differ, with dotted
/// paths (`env.workspace.size [0.2,0.32] (this evaluation: [0.0,0.0])`).
pub fn json_differences(
    old: &serde_json::Value,
    new: &serde_json::Value,
    new_label: &str,
) -> Vec<String> {
    let mut out = Vec::new();
    walk("", old, new, new_label, &mut out);
    out
}

fn walk(
    at: &str,
    a: &serde_json::Value,
    b: &serde_json::Value,
    label: &str,
    out: &mut Vec<String>,
) {
    match (a, b) {
        (serde_json::Value::Object(x), serde_json::Value::Object(y)) => {
            let keys: std::collections::BTreeSet<&String> = x.keys().chain(y.keys()).collect();
            for k in keys {
                let null = serde_json::Value::Null;
                let name = if at.is_empty() {
                    k.clone()
                } else {
                    format!("{at}.{k}")
                };
                walk(
                    &name,
                    x.get(k).unwrap_or(&null),
                    y.get(k).unwrap_or(&null),
                    label,
                    out,
                );
            }
        }
        _ if a != b => out.push(format!("{at} {a} ({label}: {b})")),
        _ => {}
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn differences_name_every_changed_leaf_by_its_path() {
        let a = serde_json::json!({"task": "key", "env": {"timeout": 60.0, "size": [1, 2]}});
        let b =
            serde_json::json!({"task": "key", "env": {"timeout": 30.0, "size": [1, 2]}, "seed": 3});
        assert_eq!(
            json_differences(&a, &b, "now"),
            vec![
                "env.timeout 60.0 (now: 30.0)".to_string(),
                "seed null (now: 3)".to_string()
            ]
        );
        assert!(json_differences(&a, &a, "now").is_empty());
    }
}
