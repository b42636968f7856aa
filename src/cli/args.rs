//! A small command-line parser: `--key value` options (repeatable), `--flag` switches, nothing positional.

use imitdiff::{Error, Result};

pub struct Args {
    pairs: Vec<(String, Option<String>)>,
    used: Vec<bool>,
}

impl Args {
    /// `flags` are the options that take no value.
    pub fn parse(raw: &[String], flags: &[&str]) -> Result<Args> {
        let mut pairs = Vec::new();
        let mut it = raw.iter();
        while let Some(a) = it.next() {
            let Some(key) = a.strip_prefix("--") else {
                return Err(usage(format!("unexpected argument `{a}` (options start with --)")));
            };
            if flags.contains(&key) {
                pairs.push((key.to_string(), None));
            } else {
                let value = it.next().ok_or_else(|| usage(format!("--{key} needs a value")))?;
                pairs.push((key.to_string(), Some(value.clone())));
            }
        }
        let used = vec![false; pairs.len()];
        Ok(Args { pairs, used })
    }

    /// Every value given for `key`, in order.
    pub fn all(&mut self, key: &str) -> Vec<String> {
        let mut out = Vec::new();
        for (i, (k, v)) in self.pairs.iter().enumerate() {
            if k == key {
                self.used[i] = true;
                out.extend(v.clone());
            }
        }
        out
    }

    pub fn get(&mut self, key: &str) -> Result<Option<String>> {
        let mut all = self.all(key);
        if all.len() > 1 {
            return Err(usage(format!("--{key} given {} times", all.len())));
        }
        Ok(all.pop())
    }

    pub fn get_or(&mut self, key: &str, default: &str) -> Result<String> {
        Ok(self.get(key)?.unwrap_or_else(|| default.to_string()))
    }

    pub fn parsed<T: std::str::FromStr>(&mut self, key: &str, default: T) -> Result<T> {
        match self.get(key)? {
            None => Ok(default),
            Some(v) => v.parse().map_err(|_| usage(format!("--{key}: cannot parse `{v}`"))),
        }
    }

    pub fn flag(&mut self, key: &str) -> bool {
        let mut found = false;
        for (i, (k, v)) in self.pairs.iter().enumerate() {
            if k == key && v.is_none() {
                self.used[i] = true;
                found = true;
            }
        }
        found
    }

    /// Fails on any option the command did not ask for (a typo must not be silently ignored).
    pub fn finish(self) -> Result<()> {
        match self.pairs.iter().zip(&self.used).find(|(_, &u)| !u) {
            Some(((k, _), _)) => Err(usage(format!("unknown option --{k}"))),
            None => Ok(()),
        }
    }
}

pub fn usage(msg: String) -> Error {
    Error::Config { field: "command line".into(), msg }
}
