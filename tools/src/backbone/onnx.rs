//! The parts of an ONNX model (protobuf `ModelProto`) that weight conversion needs: the
//! graph's float initializers (name, dims, values from `raw_data` or `float_data`) and its
//! nodes (name, op type, inputs). A protobuf wire-format reader of its own: varints,
//! length-delimited fields, fixed 32/64-bit fields; unknown fields are skipped.

use std::collections::BTreeMap;

use sago_engine::gold::HostTensor;

/// A node: its name, operator and input names.
#[derive(Clone, Debug, Default)]
pub struct Node {
    pub name: String,
    pub op_type: String,
    pub inputs: Vec<String>,
}

/// The graph's float initializers and nodes.
#[derive(Debug, Default)]
pub struct Graph {
    pub initializers: BTreeMap<String, HostTensor>,
    pub nodes: Vec<Node>,
}

struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
}

/// One field: number and value.
enum Value<'a> {
    Varint(u64),
    Bytes(&'a [u8]),
    Fixed,
}

impl<'a> Reader<'a> {
    fn new(buf: &'a [u8]) -> Self {
        Reader { buf, pos: 0 }
    }

    fn varint(&mut self) -> Result<u64, String> {
        let mut v = 0u64;
        for shift in (0..64).step_by(7) {
            let b = *self.buf.get(self.pos).ok_or("truncated varint")?;
            self.pos += 1;
            v |= ((b & 0x7f) as u64) << shift;
            if b & 0x80 == 0 {
                return Ok(v);
            }
        }
        Err("varint longer than 10 bytes".into())
    }

    fn next(&mut self) -> Result<Option<(u64, Value<'a>)>, String> {
        if self.pos >= self.buf.len() {
            return Ok(None);
        }
        let key = self.varint()?;
        let (field, wire) = (key >> 3, key & 7);
        let skip = |r: &mut Self, n: usize| -> Result<(), String> {
            if r.buf.len() - r.pos < n {
                return Err(format!("field {field} truncated"));
            }
            r.pos += n;
            Ok(())
        };
        let v = match wire {
            0 => Value::Varint(self.varint()?),
            1 => {
                skip(self, 8)?;
                Value::Fixed
            }
            2 => {
                let n = self.varint()? as usize;
                let start = self.pos;
                skip(self, n)?;
                Value::Bytes(&self.buf[start..start + n])
            }
            5 => {
                skip(self, 4)?;
                Value::Fixed
            }
            w => {
                return Err(format!(
                    "field {field} has wire type {w} (0, 1, 2 or 5 expected)"
                ))
            }
        };
        Ok(Some((field, v)))
    }
}

fn string(b: &[u8]) -> Result<String, String> {
    String::from_utf8(b.to_vec()).map_err(|_| "a name is not UTF-8".to_string())
}

/// Parses a model's bytes; `what` names the file in errors.
pub fn parse(bytes: &[u8], what: &str) -> Result<Graph, String> {
    let bad = |e: String| format!("{what}: not a readable ONNX model: {e}");
    let mut r = Reader::new(bytes);
    let mut graph = None;
    while let Some((f, v)) = r.next().map_err(bad)? {
        if let (7, Value::Bytes(b)) = (f, v) {
            graph = Some(parse_graph(b).map_err(bad)?);
        }
    }
    graph.ok_or_else(|| bad("no graph".into()))
}

fn parse_graph(b: &[u8]) -> Result<Graph, String> {
    let mut g = Graph::default();
    let mut r = Reader::new(b);
    while let Some((f, v)) = r.next()? {
        match (f, v) {
            (1, Value::Bytes(n)) => g.nodes.push(parse_node(n)?),
            (5, Value::Bytes(t)) => {
                if let Some((name, t)) = parse_tensor(t)? {
                    g.initializers.insert(name, t);
                }
            }
            _ => {}
        }
    }
    Ok(g)
}

fn parse_node(b: &[u8]) -> Result<Node, String> {
    let mut n = Node::default();
    let mut r = Reader::new(b);
    while let Some((f, v)) = r.next()? {
        match (f, v) {
            (1, Value::Bytes(s)) => n.inputs.push(string(s)?),
            (3, Value::Bytes(s)) => n.name = string(s)?,
            (4, Value::Bytes(s)) => n.op_type = string(s)?,
            _ => {}
        }
    }
    Ok(n)
}

/// A float tensor, or None for other element types (which conversion never needs).
fn parse_tensor(b: &[u8]) -> Result<Option<(String, HostTensor)>, String> {
    const FLOAT: u64 = 1;
    let mut r = Reader::new(b);
    let (mut dims, mut dtype, mut name) = (vec![], 0, String::new());
    let (mut raw, mut floats): (Option<&[u8]>, Vec<f32>) = (None, vec![]);
    let mut external = false;
    while let Some((f, v)) = r.next()? {
        match (f, v) {
            (1, Value::Varint(d)) => dims.push(d as usize),
            (1, Value::Bytes(p)) => {
                let mut pr = Reader::new(p);
                while pr.pos < p.len() {
                    dims.push(pr.varint()? as usize);
                }
            }
            (2, Value::Varint(t)) => dtype = t,
            (4, Value::Bytes(p)) => floats.extend(
                p.chunks_exact(4)
                    .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])),
            ),
            (8, Value::Bytes(s)) => name = string(s)?,
            (9, Value::Bytes(p)) => raw = Some(p),
            (14, Value::Varint(1)) => external = true,
            _ => {}
        }
    }
    if dtype != FLOAT {
        return Ok(None);
    }
    if external {
        return Err(format!("initializer {name} is stored in an external file"));
    }
    let data = match raw {
        Some(p) => p
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect(),
        None => floats,
    };
    let n: usize = dims.iter().product();
    if data.len() != n {
        return Err(format!(
            "initializer {name}: {} values for dims {dims:?}",
            data.len()
        ));
    }
    Ok(Some((name, HostTensor { shape: dims, data })))
}

/// Hugging Face `Dinov2Model` tensors from a PyTorch ONNX export of a model whose backbone
/// sits under `backbone.`: named initializers keep their names (prefix dropped); each
/// linear layer's weight, which the export stores transposed ([in, out]) under an
/// anonymous name, is named after the `MatMul` node that reads it; the position table,
/// which the export splits into an anonymous CLS row [1, 1, D] and patch rows [1, G², D]
/// read under `/backbone/embeddings/`, is joined again.
pub fn dinov2_tensors(g: &Graph, what: &str) -> Result<BTreeMap<String, HostTensor>, String> {
    let bad = |m: String| format!("{what}: {m}");
    let mut out = BTreeMap::new();
    for (name, t) in &g.initializers {
        if let Some(n) = name.strip_prefix("backbone.") {
            out.insert(n.to_string(), t.clone());
        }
    }
    let (mut cls_pos, mut patch_pos) = (vec![], vec![]);
    for node in &g.nodes {
        let Some(rest) = node.name.strip_prefix("/backbone/") else {
            continue;
        };
        for input in &node.inputs {
            let Some(t) = g.initializers.get(input) else {
                continue;
            };
            if input.starts_with("backbone.") {
                continue;
            }
            if node.op_type == "MatMul" && t.shape.len() == 2 {
                let path = rest.strip_suffix("/MatMul").ok_or_else(|| {
                    bad(format!("MatMul node {} has an unexpected name", node.name))
                })?;
                let (i, o) = (t.shape[0], t.shape[1]);
                let mut data = vec![0.0f32; i * o];
                for r in 0..i {
                    for c in 0..o {
                        data[c * i + r] = t.data[r * o + c];
                    }
                }
                let name = format!("{}.weight", path.replace('/', "."));
                out.insert(
                    name,
                    HostTensor {
                        shape: vec![o, i],
                        data,
                    },
                );
            } else if rest.starts_with("embeddings/") && t.shape.len() == 3 && t.shape[0] == 1 {
                if t.shape[1] == 1 {
                    cls_pos.push(input.clone());
                } else {
                    patch_pos.push(input.clone());
                }
            }
        }
    }
    cls_pos.dedup();
    patch_pos.dedup();
    match (cls_pos.as_slice(), patch_pos.as_slice()) {
        ([c], [p]) => {
            let (c, p) = (&g.initializers[c], &g.initializers[p]);
            if c.shape[2] != p.shape[2] {
                return Err(bad(format!(
                    "position rows {:?} and {:?} differ in width",
                    c.shape, p.shape
                )));
            }
            let mut data = c.data.clone();
            data.extend_from_slice(&p.data);
            out.insert(
                "embeddings.position_embeddings".into(),
                HostTensor {
                    shape: vec![1, p.shape[1] + 1, p.shape[2]],
                    data,
                },
            );
        }
        _ => {
            return Err(bad(format!(
                "expected one anonymous CLS position row and one patch table under /backbone/embeddings/, found {cls_pos:?} and {patch_pos:?}"
            )))
        }
    }
    Ok(out)
}
