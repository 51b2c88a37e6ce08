//! `--set KEY=VALUE`: one field of a run's creation request, given on the command line.

use std::str::FromStr;

use serde_json::{Map, Value};

/// One field of the `POST /api/runs` body. The value is JSON when it parses as JSON (numbers,
/// booleans, `null`, arrays, objects), else the text itself (`rule=q-learning`); a dotted key
/// names a field inside an object (`deployment.baseline_share=0`,
/// `exploration.epsilon=0.2`). Which fields exist is the server's to say: it refuses unknown ones.
#[derive(Debug, Clone, PartialEq)]
pub struct Setting {
    path: Vec<String>,
    value: Value,
}

/// Why a `--set` cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SettingError {
    /// No `=` between the key and the value.
    #[error("expected KEY=VALUE, got {0:?}")]
    NoValue(String),
    /// An empty key, or an empty name between dots.
    #[error("the key must be field names joined by dots, got {0:?}")]
    BadKey(String),
    /// The field is already set, by a flag or an earlier `--set`.
    #[error("--set {0}: the field is already given (by a flag or another --set)")]
    Twice(String),
    /// A dotted key goes through a field whose value is not an object.
    #[error("--set {key}: {parent} is not an object")]
    NotAnObject {
        /// The whole key.
        key: String,
        /// The field on its path that holds something else.
        parent: String,
    },
}

impl FromStr for Setting {
    type Err = SettingError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let (key, text) = s
            .split_once('=')
            .ok_or_else(|| SettingError::NoValue(s.to_string()))?;
        let path: Vec<String> = key.split('.').map(str::to_string).collect();
        if path.iter().any(|name| name.trim().is_empty()) {
            return Err(SettingError::BadKey(key.to_string()));
        }
        let value = serde_json::from_str(text).unwrap_or_else(|_| Value::String(text.into()));
        Ok(Self { path, value })
    }
}

impl Setting {
    /// The dotted key, as given.
    pub fn key(&self) -> String {
        self.path.join(".")
    }

    /// Sets the field in `body`, creating the objects on its path; a field already set is
    /// refused rather than silently replaced.
    pub fn apply(&self, body: &mut Map<String, Value>) -> Result<(), SettingError> {
        let (last, parents) = self.path.split_last().expect("a parsed setting has a key");
        let mut object = body;
        for (depth, name) in parents.iter().enumerate() {
            let entry = object
                .entry(name.clone())
                .or_insert_with(|| Value::Object(Map::new()));
            object = entry
                .as_object_mut()
                .ok_or_else(|| SettingError::NotAnObject {
                    key: self.key(),
                    parent: self.path[..=depth].join("."),
                })?;
        }
        if object.contains_key(last) {
            return Err(SettingError::Twice(self.key()));
        }
        object.insert(last.clone(), self.value.clone());
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use serde_json::json;

    use super::*;

    fn applied(settings: &[&str]) -> Result<Value, SettingError> {
        let mut body = Map::new();
        for s in settings {
            s.parse::<Setting>()?.apply(&mut body)?;
        }
        Ok(Value::Object(body))
    }

    #[test]
    fn values_are_json_when_they_parse_and_text_otherwise() {
        let body = applied(&[
            "loops=5",
            "epsilon=0.2",
            "flag=true",
            "nothing=null",
            "rule=q-learning",
            "name=my run",
            "code=007",
            "empty=",
            r#"exploration={"epsilon": 0.2}"#,
            "actions=[[0.0], [1.5]]",
        ])
        .unwrap();
        assert_eq!(
            body,
            json!({"loops": 5, "epsilon": 0.2, "flag": true, "nothing": null,
                   "rule": "q-learning", "name": "my run", "code": "007", "empty": "",
                   "exploration": {"epsilon": 0.2}, "actions": [[0.0], [1.5]]})
        );
    }

    #[test]
    fn only_the_first_equals_sign_splits_key_and_value() {
        assert_eq!(applied(&["name=a=b"]).unwrap(), json!({"name": "a=b"}));
    }

    #[test]
    fn dotted_keys_nest_and_share_their_parents() {
        let body = applied(&[
            "deployment.baseline_share=0",
            "deployment.min_episodes=2",
            "a.b.c=3",
        ])
        .unwrap();
        assert_eq!(
            body,
            json!({"deployment": {"baseline_share": 0, "min_episodes": 2},
                   "a": {"b": {"c": 3}}})
        );
    }

    #[test]
    fn a_setting_without_a_value_or_with_an_empty_name_is_refused() {
        assert_eq!(
            "loops".parse::<Setting>(),
            Err(SettingError::NoValue("loops".into()))
        );
        for key in ["", ".a", "a.", "a..b", " "] {
            assert_eq!(
                format!("{key}=1").parse::<Setting>(),
                Err(SettingError::BadKey(key.into())),
                "{key:?}"
            );
        }
    }

    #[test]
    fn a_field_given_twice_is_refused() {
        assert_eq!(
            applied(&["loops=5", "loops=6"]),
            Err(SettingError::Twice("loops".into()))
        );
        assert_eq!(
            applied(&["deployment.confidence=0.9", "deployment.confidence=0.8"]),
            Err(SettingError::Twice("deployment.confidence".into()))
        );
    }

    #[test]
    fn a_dotted_key_through_a_value_that_is_not_an_object_is_refused() {
        let e = applied(&["loops=5", "loops.inner=1"]).unwrap_err();
        assert_eq!(
            e,
            SettingError::NotAnObject {
                key: "loops.inner".into(),
                parent: "loops".into()
            }
        );
        assert_eq!(e.to_string(), "--set loops.inner: loops is not an object");
    }
}
