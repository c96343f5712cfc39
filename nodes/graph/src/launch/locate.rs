//! Where each key of a YAML document is: a map from paths (`nodes[1].params.rate_hz`)
//! to 1-based line numbers, so errors found after deserialising (unknown node, duplicate
//! name, a param the node's Config rejects) can still name the line.

use std::collections::HashMap;
use yaml_rust2::parser::{Event, MarkedEventReceiver, Parser};
use yaml_rust2::scanner::Marker;

/// Paths are dotted keys with `[i]` for sequence items: `nodes[0].remap./a`.
#[derive(Debug, Default, Clone)]
pub struct Lines {
    lines: HashMap<String, usize>,
}

enum Frame {
    Map { path: String, key: Option<String> },
    Seq { path: String, index: usize },
}

#[derive(Default)]
struct Sink {
    stack: Vec<Frame>,
    lines: HashMap<String, usize>,
}

fn join(path: &str, key: &str) -> String {
    if path.is_empty() {
        key.to_string()
    } else {
        format!("{path}.{key}")
    }
}

impl Sink {
    /// The path of the value starting now, and advance the parent past it.
    fn value_path(&mut self) -> Option<String> {
        match self.stack.last_mut()? {
            Frame::Map { path, key } => key.take().map(|k| join(path, &k)),
            Frame::Seq { path, index } => {
                let p = format!("{path}[{index}]");
                *index += 1;
                Some(p)
            }
        }
    }

    /// A scalar in a mapping with no pending key is a key: remember its line.
    fn scalar(&mut self, text: &str, line: usize) {
        if let Some(Frame::Map { path, key }) = self.stack.last_mut() {
            if key.is_none() {
                let p = join(path, text);
                self.lines.insert(p, line);
                *key = Some(text.to_string());
                return;
            }
        }
        if let Some(p) = self.value_path() {
            self.lines.entry(p).or_insert(line);
        }
    }
}

impl MarkedEventReceiver for Sink {
    fn on_event(&mut self, ev: Event, mark: Marker) {
        let line = mark.line().max(1);
        match ev {
            Event::Scalar(text, ..) => self.scalar(&text, line),
            Event::MappingStart(..) => {
                let path = if self.stack.is_empty() { Some(String::new()) } else { self.value_path() };
                let path = path.unwrap_or_default();
                self.lines.entry(path.clone()).or_insert(line);
                self.stack.push(Frame::Map { path, key: None });
            }
            Event::SequenceStart(..) => {
                let path = if self.stack.is_empty() { Some(String::new()) } else { self.value_path() };
                let path = path.unwrap_or_default();
                self.lines.entry(path.clone()).or_insert(line);
                self.stack.push(Frame::Seq { path, index: 0 });
            }
            Event::MappingEnd | Event::SequenceEnd => {
                self.stack.pop();
            }
            Event::Alias(_) => {
                self.value_path();
            }
            _ => {}
        }
    }
}

impl Lines {
    /// Index a document. A syntax error leaves the index empty (serde_yaml reports it,
    /// with its own location, when the document is deserialised).
    pub fn of(text: &str) -> Self {
        let mut sink = Sink::default();
        let mut parser = Parser::new_from_str(text);
        if parser.load(&mut sink, false).is_err() {
            return Self::default();
        }
        Self { lines: sink.lines }
    }

    /// The line of `path`, or of its nearest ancestor that is known.
    pub fn line(&self, path: &str) -> Option<usize> {
        let mut p = path;
        loop {
            if let Some(l) = self.lines.get(p) {
                return Some(*l);
            }
            let cut = p.rfind(['.', '['])?;
            p = &p[..cut];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_and_items_have_their_lines() {
        let text =
            "transport: dds\nnodes:\n  - node: a\n    name: x\n    params:\n      rate_hz: 3\n  - {node: b, name: y}\n";
        let l = Lines::of(text);
        assert_eq!(l.line("transport"), Some(1));
        assert_eq!(l.line("nodes"), Some(2));
        assert_eq!(l.line("nodes[0].node"), Some(3));
        assert_eq!(l.line("nodes[0].params.rate_hz"), Some(6));
        assert_eq!(l.line("nodes[0].params.missing"), Some(5));
        assert_eq!(l.line("nodes[1].name"), Some(7));
    }
}
