//! Test support: torch checkpoints written the way `torch.save` writes them (zip container,
//! protocol-2 pickle, one storage entry per tensor), and a small HTTP server on 127.0.0.1.

#![allow(dead_code)]

use std::io::{Read, Write};
use std::net::TcpListener;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};

/// The 741 tensors of `w` in state-dict order, as `torch_checkpoint` takes them.
pub fn tensors_of(w: &pcam_core::weights::Weights) -> Vec<(String, Vec<usize>, Vec<f32>)> {
    pcam_core::network::state_dict_spec()
        .into_iter()
        .map(|(k, shape)| {
            let data = w.tensor(&k).data.clone();
            (k, shape, data)
        })
        .collect()
}

/// How a checkpoint is written.
#[derive(Clone, Debug, Default)]
pub struct Layout {
    /// The released dict `{epoch, net, optimizer, scheduler, best_recall, best_rre}`; else a bare
    /// state dict.
    pub released_dict: bool,
    pub f16: bool,
    /// Storage location recorded for every tensor (`cpu`, `cuda:0`).
    pub location: Option<String>,
    /// Prefix of every key (`module.` for DataParallel checkpoints).
    pub prefix: String,
    /// A global named in the pickle (as the optimizer's extra state), e.g. `os\nsystem`.
    pub extra_global: Option<(String, String)>,
}

struct Pickle {
    out: Vec<u8>,
}

impl Pickle {
    fn op(&mut self, b: u8) {
        self.out.push(b);
    }
    fn string(&mut self, s: &str) {
        self.op(b'X');
        self.out.extend((s.len() as u32).to_le_bytes());
        self.out.extend(s.as_bytes());
    }
    fn int(&mut self, v: i32) {
        self.op(b'J');
        self.out.extend(v.to_le_bytes());
    }
    fn global(&mut self, module: &str, name: &str) {
        self.op(b'c');
        self.out.extend(format!("{module}\n{name}\n").as_bytes());
    }
    fn tuple_of_ints(&mut self, v: &[usize]) {
        self.op(b'(');
        for &x in v {
            self.int(x as i32);
        }
        self.op(b't');
    }
    fn ordered_dict_empty(&mut self) {
        self.global("collections", "OrderedDict");
        self.op(b')');
        self.op(b'R');
    }
}

/// `torch.save` bytes of `tensors` (name, shape, values) in `layout`.
pub fn torch_checkpoint(tensors: &[(String, Vec<usize>, Vec<f32>)], layout: &Layout) -> Vec<u8> {
    let mut p = Pickle { out: vec![0x80, 2] };
    let storage_type = if layout.f16 {
        "HalfStorage"
    } else {
        "FloatStorage"
    };
    let location = layout.location.clone().unwrap_or_else(|| "cpu".into());
    let state_dict = |p: &mut Pickle| {
        p.global("collections", "OrderedDict");
        p.op(b')');
        p.op(b'R');
        p.op(b'(');
        for (k, (name, shape, values)) in tensors.iter().enumerate() {
            p.string(&format!("{}{name}", layout.prefix));
            p.global("torch._utils", "_rebuild_tensor_v2");
            p.op(b'(');
            // persistent id ('storage', torch.FloatStorage, key, location, numel)
            p.op(b'(');
            p.string("storage");
            p.global("torch", storage_type);
            p.string(&k.to_string());
            p.string(&location);
            p.int(values.len() as i32);
            p.op(b't');
            p.op(b'Q');
            p.int(0);
            p.tuple_of_ints(shape);
            let mut stride = vec![1usize; shape.len()];
            for i in (0..shape.len().saturating_sub(1)).rev() {
                stride[i] = stride[i + 1] * shape[i + 1];
            }
            p.tuple_of_ints(&stride);
            p.op(0x89); // False
            p.ordered_dict_empty();
            p.op(b't');
            p.op(b'R');
        }
        p.op(b'u');
    };
    if layout.released_dict {
        p.op(b'}');
        p.op(b'(');
        p.string("epoch");
        p.int(99);
        p.string("net");
        state_dict(&mut p);
        p.string("optimizer");
        p.op(b'}');
        p.op(b'(');
        p.string("param_groups");
        p.op(b']');
        if let Some((m, n)) = &layout.extra_global {
            p.string("extra");
            p.global(m, n);
            p.op(b'(');
            p.string("echo hello");
            p.op(b't');
            p.op(b'R');
        }
        p.op(b'u');
        p.string("scheduler");
        p.op(b'}');
        p.op(b'(');
        p.string("milestones");
        p.global("collections", "Counter");
        p.op(b'(');
        p.op(b'}');
        p.op(b'(');
        p.int(60);
        p.int(1);
        p.int(80);
        p.int(1);
        p.op(b'u');
        p.op(b't');
        p.op(b'R');
        p.op(b'u');
        p.string("best_recall");
        p.op(b'G');
        p.out.extend(0.92f64.to_be_bytes());
        p.op(b'u');
    } else {
        state_dict(&mut p);
    }
    p.op(b'.');

    let mut zip = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let stored =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    zip.start_file("archive/data.pkl", stored).unwrap();
    zip.write_all(&p.out).unwrap();
    for (k, (_, _, values)) in tensors.iter().enumerate() {
        zip.start_file(format!("archive/data/{k}"), stored).unwrap();
        let bytes: Vec<u8> = if layout.f16 {
            values
                .iter()
                .flat_map(|v| half::f16::from_f32(*v).to_le_bytes())
                .collect()
        } else {
            values.iter().flat_map(|v| v.to_le_bytes()).collect()
        };
        zip.write_all(&bytes).unwrap();
    }
    zip.start_file("archive/byteorder", stored).unwrap();
    zip.write_all(b"little").unwrap();
    zip.start_file("archive/version", stored).unwrap();
    zip.write_all(b"3\n").unwrap();
    zip.finish().unwrap().into_inner()
}

/// An archive in the released folder structure: `trained_models/<entry>` → bytes.
pub fn release_archive(entries: &[(String, Vec<u8>)]) -> Vec<u8> {
    let mut zip = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let stored =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    for (name, bytes) in entries {
        zip.start_file(format!("trained_models/{name}"), stored)
            .unwrap();
        zip.write_all(bytes).unwrap();
    }
    zip.finish().unwrap().into_inner()
}

/// How the server answers.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Serve {
    /// 200, or 206 for a Range request.
    Whole,
    /// The first response promises everything and closes after a third; later ones honour Range.
    BreakOnce,
    /// Every response closes after a third of what it promised.
    BreakAlways,
    /// Every response is this status with no body.
    Status(u16),
}

/// A server on 127.0.0.1 serving `body` at any path; returns its base URL and the request count.
pub fn serve(body: Vec<u8>, mode: Serve) -> (String, Arc<AtomicUsize>) {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let port = listener.local_addr().unwrap().port();
    let count = Arc::new(AtomicUsize::new(0));
    let seen = count.clone();
    std::thread::spawn(move || {
        for stream in listener.incoming() {
            let Ok(mut stream) = stream else { continue };
            let n = seen.fetch_add(1, Ordering::SeqCst);
            let mut head = Vec::new();
            let mut byte = [0u8; 1];
            while !head.ends_with(b"\r\n\r\n") {
                match stream.read(&mut byte) {
                    Ok(1) => head.push(byte[0]),
                    _ => break,
                }
            }
            let head = String::from_utf8_lossy(&head).to_ascii_lowercase();
            let start: usize = head
                .lines()
                .find_map(|l| l.strip_prefix("range: bytes="))
                .and_then(|r| r.trim().trim_end_matches('-').parse().ok())
                .unwrap_or(0);
            if let Serve::Status(code) = mode {
                let _ = write!(
                    stream,
                    "HTTP/1.1 {code} Nope\r\ncontent-length: 0\r\nconnection: close\r\n\r\n"
                );
                continue;
            }
            let rest = &body[start.min(body.len())..];
            let status = if start > 0 {
                format!(
                    "206 Partial Content\r\ncontent-range: bytes {start}-{}/{}",
                    body.len() - 1,
                    body.len()
                )
            } else {
                "200 OK".to_string()
            };
            let _ = write!(
                stream,
                "HTTP/1.1 {status}\r\ncontent-length: {}\r\nconnection: close\r\n\r\n",
                rest.len()
            );
            let cut = match mode {
                Serve::BreakOnce if n == 0 => rest.len() / 3,
                Serve::BreakAlways => rest.len() / 3,
                _ => rest.len(),
            };
            let _ = stream.write_all(&rest[..cut]);
            let _ = stream.flush();
        }
    });
    (format!("http://127.0.0.1:{port}"), count)
}
