//! Helpers shared by the text-header formats (PCD, PLY): header lines with their line
//! numbers and byte offsets, and a whitespace token stream over an ASCII body that knows
//! which line each token is on.

/// One header line: 1-based number, the text without `\r\n`, and where the next line starts.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Line<'a> {
    pub number: usize,
    pub text: &'a str,
    pub next: usize,
}

/// The line starting at byte `start` (`None` at the end of the data). Bytes that are not
/// UTF-8 make the line `None`-free but unmatchable: they are replaced by an empty string
/// marker so the caller reports a bad header rather than panicking.
pub(crate) fn line_at(data: &[u8], start: usize, number: usize) -> Option<Line<'_>> {
    let rest = data.get(start..)?;
    if rest.is_empty() {
        return None;
    }
    let end = rest.iter().position(|b| *b == b'\n');
    let (raw, next) = match end {
        Some(e) => (&rest[..e], start + e + 1),
        None => (rest, data.len()),
    };
    let raw = raw.strip_suffix(b"\r").unwrap_or(raw);
    let text = std::str::from_utf8(raw).unwrap_or("\u{fffd}");
    Some(Line { number, text, next })
}

/// Whitespace-separated tokens of an ASCII body, each with its 1-based line number.
#[derive(Debug)]
pub(crate) struct Tokens<'a> {
    data: &'a [u8],
    pos: usize,
    pub line: usize,
}

impl<'a> Tokens<'a> {
    pub fn new(data: &'a [u8], first_line: usize) -> Self {
        Self { data, pos: 0, line: first_line }
    }

    /// Skip to the start of the next line (PCD: one point per line).
    pub fn skip_blank(&mut self) {
        while let Some(&b) = self.data.get(self.pos) {
            if b == b'\n' {
                self.line += 1;
            } else if !b.is_ascii_whitespace() {
                break;
            }
            self.pos += 1;
        }
    }

    /// The next token on the current line only (`None` at a line end or the data end).
    pub fn next_on_line(&mut self) -> Option<&'a [u8]> {
        while let Some(&b) = self.data.get(self.pos) {
            if b == b'\n' || !b.is_ascii_whitespace() {
                break;
            }
            self.pos += 1;
        }
        self.take_word()
    }

    /// The next token anywhere (PLY: elements may span lines).
    pub fn next_any(&mut self) -> Option<&'a [u8]> {
        self.skip_blank();
        self.take_word()
    }

    fn take_word(&mut self) -> Option<&'a [u8]> {
        let start = self.pos;
        while let Some(&b) = self.data.get(self.pos) {
            if b.is_ascii_whitespace() {
                break;
            }
            self.pos += 1;
        }
        (self.pos > start).then(|| &self.data[start..self.pos])
    }

    /// Consume the rest of the current line including its `\n`.
    pub fn end_line(&mut self) {
        while let Some(&b) = self.data.get(self.pos) {
            self.pos += 1;
            if b == b'\n' {
                self.line += 1;
                break;
            }
        }
    }

    pub fn at_end(&self) -> bool {
        self.pos >= self.data.len()
    }
}

/// Parse a token as a number of a PCD/PLY scalar type; integers also accept a float
/// spelling with an integral value ("3.0"), floats accept nan/inf.
pub(crate) fn parse_number(tok: &[u8], float: bool) -> Option<f64> {
    let s = std::str::from_utf8(tok).ok()?;
    if float {
        return s.parse::<f64>().ok();
    }
    if let Ok(v) = s.parse::<i64>() {
        return Some(v as f64);
    }
    if let Ok(v) = s.parse::<u64>() {
        return Some(v as f64);
    }
    let v = s.parse::<f64>().ok()?;
    (v.fract() == 0.0).then_some(v)
}
