//! The body of `POST /api/runs` that `runs create`'s flags describe (`docs/protocol.md`, "Runs").

use anyhow::Context;
use serde_json::{Map, Value};

use crate::args::Create;

/// The request: the flags' fields (`task` or `spec`, `preset`, `rule`, `name`, `seed`,
/// `deployment`), then each `--set` in order. The server validates it all; a field given twice
/// is refused here, so no flag silently wins over another.
pub fn body(create: &Create) -> anyhow::Result<Map<String, Value>> {
    let mut body = Map::new();
    if let Some(path) = &create.spec {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading the spec {}", path.display()))?;
        let spec: Value = serde_json::from_str(&text)
            .with_context(|| format!("the spec {} is not JSON", path.display()))?;
        body.insert("spec".into(), spec);
    }
    let text = |v: &Option<String>| v.clone().map(Value::String);
    for (key, value) in [
        ("task", text(&create.task)),
        ("preset", text(&create.preset)),
        ("rule", text(&create.rule)),
        ("name", text(&create.name)),
        ("seed", create.seed.map(Value::from)),
        ("deployment", create.deployment.clone().map(Value::Object)),
    ] {
        if let Some(value) = value {
            body.insert(key.into(), value);
        }
    }
    for setting in &create.settings {
        setting.apply(&mut body)?;
    }
    Ok(body)
}

#[cfg(test)]
mod tests {
    use serde_json::json;

    use super::*;

    fn create(task: Option<&str>) -> Create {
        Create {
            task: task.map(Into::into),
            spec: None,
            preset: None,
            rule: None,
            name: None,
            seed: None,
            deployment: None,
            settings: Vec::new(),
        }
    }

    #[test]
    fn flags_and_settings_make_one_body() {
        let mut c = create(Some("rotate"));
        c.preset = Some("paper".into());
        c.seed = Some(7);
        c.deployment = Some(json!({"baseline_share": 0}).as_object().cloned().unwrap());
        c.settings = vec![
            "episodes_per_phase=3".parse().unwrap(),
            "deployment.min_episodes=2".parse().unwrap(),
        ];
        assert_eq!(
            Value::Object(body(&c).unwrap()),
            json!({"task": "rotate", "preset": "paper", "seed": 7, "episodes_per_phase": 3,
                   "deployment": {"baseline_share": 0, "min_episodes": 2}})
        );
    }

    #[test]
    fn a_setting_that_repeats_a_flag_is_refused() {
        let mut c = create(Some("rotate"));
        c.seed = Some(7);
        c.settings = vec!["seed=8".parse().unwrap()];
        let e = body(&c).unwrap_err();
        assert!(e.to_string().contains("--set seed"), "{e}");
    }

    #[test]
    fn a_spec_file_is_sent_as_the_spec() {
        let dir = std::env::temp_dir().join(format!("qbatch-operator-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let good = dir.join("spec.json");
        std::fs::write(&good, r#"{"name": "walker", "gamma": 0.98}"#).unwrap();
        let bad = dir.join("bad.json");
        std::fs::write(&bad, "name: walker").unwrap();

        let mut c = create(None);
        c.spec = Some(good);
        c.name = Some("mine".into());
        let sent = body(&c);
        c.spec = Some(bad.clone());
        let not_json = body(&c).unwrap_err();
        c.spec = Some(dir.join("missing.json"));
        let missing = body(&c).unwrap_err();
        std::fs::remove_dir_all(&dir).unwrap();

        assert_eq!(
            Value::Object(sent.unwrap()),
            json!({"spec": {"name": "walker", "gamma": 0.98}, "name": "mine"})
        );
        assert!(
            format!("{not_json:#}").contains("bad.json is not JSON"),
            "{not_json:#}"
        );
        assert!(
            format!("{missing:#}").contains("reading the spec"),
            "{missing:#}"
        );
    }
}
