//! The globals a pickle names, read opcode by opcode without building anything (the allow-list
//! check of a torch checkpoint runs on them before the checkpoint is parsed).

use std::collections::HashMap;

type Scan<T> = std::result::Result<T, String>;

/// The state of a scan: the position, the strings the last opcodes pushed (None: something
/// else) and the memo of strings (for STACK_GLOBAL), and the globals found so far.
struct Scanner<'a> {
    data: &'a [u8],
    pos: usize,
    pushed: Vec<Option<String>>,
    memo: HashMap<u64, String>,
    globals: Vec<String>,
}

/// What an opcode leaves for STACK_GLOBAL to see.
enum Pushes {
    /// A value: a literal string, or something else (None).
    Value(Option<String>),
    /// Nothing (memo operations).
    Nothing,
}

impl<'a> Scanner<'a> {
    fn take(&mut self, n: usize) -> Scan<&'a [u8]> {
        let pos = self.pos;
        let end = pos
            .checked_add(n)
            .filter(|&e| e <= self.data.len())
            .ok_or_else(|| format!("truncated at byte {pos} (wanted {n} more bytes)"))?;
        self.pos = end;
        Ok(&self.data[pos..end])
    }

    fn line(&mut self) -> Scan<String> {
        let pos = self.pos;
        let rest = &self.data[pos..];
        let n = rest
            .iter()
            .position(|&b| b == b'\n')
            .ok_or_else(|| format!("unterminated line at byte {pos}"))?;
        self.pos += n + 1;
        Ok(String::from_utf8_lossy(&rest[..n]).into_owned())
    }

    fn uint(&mut self, n: usize) -> Scan<u64> {
        Ok(self
            .take(n)?
            .iter()
            .rev()
            .fold(0u64, |a, &x| (a << 8) | x as u64))
    }

    /// The memo's string at `idx` (None when it holds something else).
    fn recall(&self, idx: u64) -> Pushes {
        Pushes::Value(self.memo.get(&idx).filter(|s| !s.is_empty()).cloned())
    }

    /// Memoises the last pushed string at `idx`.
    fn remember(&mut self, idx: u64) -> Pushes {
        if let Some(Some(s)) = self.pushed.last() {
            self.memo.insert(idx, s.clone());
        }
        Pushes::Nothing
    }

    /// The opcodes that name globals or move values through the memo.
    fn control(&mut self, op: u8) -> Option<Scan<Pushes>> {
        let pushes = match op {
            // MEMOIZE
            0x94 => {
                let s = match self.pushed.last() {
                    Some(Some(s)) => s.clone(),
                    _ => String::new(),
                };
                self.memo.insert(self.memo.len() as u64, s);
                Pushes::Nothing
            }
            // STACK_GLOBAL
            0x93 => {
                let n = self.pushed.len();
                match (n >= 2).then(|| (&self.pushed[n - 2], &self.pushed[n - 1])) {
                    Some((Some(m), Some(name))) => self.globals.push(format!("{m}.{name}")),
                    _ => {
                        return Some(Err(
                            "STACK_GLOBAL with names that are not literal strings".into()
                        ));
                    }
                }
                Pushes::Value(None)
            }
            // GLOBAL, INST
            b'c' | b'i' => match self.line().and_then(|m| Ok((m, self.line()?))) {
                Ok((m, name)) => {
                    self.globals.push(format!("{m}.{name}"));
                    Pushes::Value(None)
                }
                Err(e) => return Some(Err(e)),
            },
            0x82..=0x84 => {
                return Some(Err(
                    "extension-registry codes (EXT) are not supported".into()
                ));
            }
            b'h' | b'j' => match self.uint(if op == b'h' { 1 } else { 4 }) {
                Ok(idx) => self.recall(idx),
                Err(e) => return Some(Err(e)),
            },
            b'q' | b'r' => match self.uint(if op == b'q' { 1 } else { 4 }) {
                Ok(idx) => self.remember(idx),
                Err(e) => return Some(Err(e)),
            },
            b'g' | b'p' => {
                let what = if op == b'g' { "GET" } else { "PUT" };
                let idx = match self.line() {
                    Ok(l) => l
                        .trim()
                        .parse::<u64>()
                        .map_err(|_| format!("bad {what} index")),
                    Err(e) => Err(e),
                };
                match idx {
                    Ok(idx) if op == b'g' => self.recall(idx),
                    Ok(idx) => self.remember(idx),
                    Err(e) => return Some(Err(e)),
                }
            }
            _ => return None,
        };
        Some(Ok(pushes))
    }

    /// The opcodes that only carry an argument to skip (or a string to keep).
    fn argument(&mut self, op: u8) -> Scan<Option<String>> {
        let string = match op {
            // No argument.
            b'(' | b'0' | b'1' | b'2' | b'N' | 0x88 | 0x89 | b'}' | b']' | b')' | b't' | 0x85
            | 0x86 | 0x87 | b'a' | b'e' | b's' | b'u' | b'd' | b'l' | b'b' | b'R' | 0x81 | 0x92
            | b'o' | b'Q' | 0x8f | 0x90 | 0x91 | 0x97 | 0x98 => None,
            b'K' | 0x80 => self.take(1).map(|_| None)?,
            b'M' => self.take(2).map(|_| None)?,
            b'J' => self.take(4).map(|_| None)?,
            b'G' | 0x95 => self.take(8).map(|_| None)?,
            b'I' | b'L' | b'F' | b'P' => self.line().map(|_| None)?,
            b'S' | b'V' => Some(self.line()?.trim_matches(['\'', '"']).to_string()),
            // Length-prefixed: 1-byte, 4-byte or 8-byte length.
            0x8a | b'U' | 0x8c | b'C' | 0x8b | b'T' | b'X' | b'B' | 0x8d | 0x8e | 0x96 => {
                let width = match op {
                    0x8a | b'U' | 0x8c | b'C' => 1,
                    0x8b | b'T' | b'X' | b'B' => 4,
                    _ => 8,
                };
                let n = usize::try_from(self.uint(width)?).map_err(|_| "length overflow")?;
                let s = self.take(n)?;
                matches!(op, b'U' | 0x8c | b'T' | b'X' | 0x8d)
                    .then(|| String::from_utf8_lossy(s).into_owned())
            }
            other => {
                return Err(format!(
                    "unknown opcode 0x{other:02x} at byte {}",
                    self.pos - 1
                ));
            }
        };
        Ok(string)
    }
}

/// The `module.name` of every GLOBAL, INST and STACK_GLOBAL in the first `max_pickles` pickles of
/// `data`, read opcode by opcode (nothing is built). An extension-registry code (EXT1/2/4) or a
/// STACK_GLOBAL whose names are not literal strings is an error.
pub fn scan_globals(data: &[u8], max_pickles: usize) -> Scan<Vec<String>> {
    let mut s = Scanner {
        data,
        pos: 0,
        pushed: Vec::new(),
        memo: HashMap::new(),
        globals: Vec::new(),
    };
    let mut done = 0;
    while done < max_pickles {
        if s.pos >= data.len() {
            if done == 0 {
                return Err("empty pickle".into());
            }
            break;
        }
        let op = data[s.pos];
        s.pos += 1;
        let pushes = if op == b'.' {
            // STOP
            done += 1;
            s.pushed.clear();
            s.memo.clear();
            Pushes::Value(None)
        } else if let Some(p) = s.control(op) {
            p?
        } else {
            Pushes::Value(s.argument(op)?)
        };
        if let Pushes::Value(v) = pushes {
            s.pushed.push(v);
            if s.pushed.len() > 4 {
                s.pushed.remove(0);
            }
        }
    }
    Ok(s.globals)
}
