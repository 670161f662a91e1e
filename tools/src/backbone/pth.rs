//! Reader of PyTorch's legacy (pre-1.6, non-zip) `torch.save` files: five pickles in a row
//! (the magic number, the protocol version, the system information, the object, the list
//! of storage keys), then every storage as a little-endian u64 element count and its raw
//! little-endian elements, in the order of that list. The object must be a state dict: a
//! (possibly ordered) dict from names to tensors rebuilt by
//! `torch._utils._rebuild_tensor_v2(storage, offset, size, stride, ...)`, whose storages are
//! persistent ids `('storage', torch.XStorage, key, location, numel, view)`.
//!
//! The pickle machine below runs the opcodes of protocols 2 to 4 such files use (and a few
//! neighbours), and no others: it never calls anything, it only recognises the globals a
//! state dict names. Memoised values are copies, which is exact for what state dicts share
//! (tuples, strings, globals, storages) and is copy-on-write for the containers.

use std::collections::BTreeMap;
use std::rc::Rc;

use sago_engine::gold::HostTensor;

/// The magic number the legacy format opens with.
const MAGIC: i128 = 0x1950a86a20f9469cfc6c;
/// The only protocol version of the legacy format.
const PROTOCOL_VERSION: i128 = 1001;

/// Deepest nesting of containers accepted: a state dict nests 4 deep; the limit keeps a
/// crafted file from building values whose recursive drop would overflow the stack.
const MAX_DEPTH: u32 = 64;

/// A pickled value, as far as a state dict needs one; containers carry their nesting depth.
#[derive(Clone, Debug)]
enum V {
    None,
    Bool(bool),
    Int(i128),
    /// Read (BINFLOAT) and dropped: no state dict field needs its value.
    Float,
    Str(Rc<str>),
    Tuple(Rc<Vec<V>>, u32),
    List(Rc<Vec<V>>, u32),
    Dict(Rc<Vec<(V, V)>>, u32),
    Global(Rc<str>, Rc<str>),
    Storage(Rc<StorageRef>),
    Tensor(Rc<TensorRef>),
}

impl V {
    fn depth(&self) -> u32 {
        match self {
            V::Tuple(_, d) | V::List(_, d) | V::Dict(_, d) => *d,
            _ => 0,
        }
    }

    fn kind(&self) -> &'static str {
        match self {
            V::None => "None",
            V::Bool(_) => "a bool",
            V::Int(_) => "an int",
            V::Float => "a float",
            V::Str(_) => "a string",
            V::Tuple(..) => "a tuple",
            V::List(..) => "a list",
            V::Dict(..) => "a dict",
            V::Global(..) => "a global",
            V::Storage(_) => "a storage",
            V::Tensor(_) => "a tensor",
        }
    }
}

/// Element types of the storages a state dict holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Elem {
    F32,
    F64,
    F16,
    I64,
    I32,
    U8,
}

impl Elem {
    fn of(storage_class: &str) -> Option<Elem> {
        Some(match storage_class {
            "FloatStorage" => Elem::F32,
            "DoubleStorage" => Elem::F64,
            "HalfStorage" => Elem::F16,
            "LongStorage" => Elem::I64,
            "IntStorage" => Elem::I32,
            "ByteStorage" | "BoolStorage" => Elem::U8,
            _ => return None,
        })
    }

    fn size(self) -> usize {
        match self {
            Elem::F64 | Elem::I64 => 8,
            Elem::F32 | Elem::I32 => 4,
            Elem::F16 => 2,
            Elem::U8 => 1,
        }
    }

    fn is_float(self) -> bool {
        matches!(self, Elem::F32 | Elem::F64 | Elem::F16)
    }
}

#[derive(Debug)]
struct StorageRef {
    key: String,
    elem: Elem,
    numel: u64,
}

#[derive(Debug)]
struct TensorRef {
    storage: Rc<StorageRef>,
    offset: u64,
    size: Vec<u64>,
    stride: Vec<u64>,
}

/// One pickle run over `bytes` from `pos`: the value STOP returns and the position after it.
struct Machine<'a> {
    bytes: &'a [u8],
    pos: usize,
    what: &'a str,
    /// Which pickle of the file this is, for errors.
    part: &'a str,
    stack: Vec<V>,
    marks: Vec<usize>,
    memo: BTreeMap<u32, V>,
}

type Res<T> = Result<T, String>;

impl<'a> Machine<'a> {
    fn err(&self, at: usize, msg: impl std::fmt::Display) -> String {
        format!("{}: {} pickle, byte {at}: {msg}", self.what, self.part)
    }

    fn take(&mut self, n: usize) -> Res<&'a [u8]> {
        let at = self.pos;
        let end = at
            .checked_add(n)
            .filter(|&e| e <= self.bytes.len())
            .ok_or_else(|| {
                self.err(
                    at,
                    format!(
                        "truncated: {n} bytes expected, {} left",
                        self.bytes.len() - at
                    ),
                )
            })?;
        self.pos = end;
        Ok(&self.bytes[at..end])
    }

    fn u8(&mut self) -> Res<u8> {
        Ok(self.take(1)?[0])
    }

    fn u32(&mut self) -> Res<u32> {
        let b = self.take(4)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }

    fn u64(&mut self) -> Res<u64> {
        let b = self.take(8)?;
        Ok(u64::from_le_bytes(b.try_into().unwrap_or_default()))
    }

    fn line(&mut self, at: usize) -> Res<&'a str> {
        let rest = &self.bytes[self.pos..];
        let n = rest
            .iter()
            .position(|&b| b == b'\n')
            .ok_or_else(|| self.err(at, "GLOBAL: no newline after the name"))?;
        let s = std::str::from_utf8(&rest[..n])
            .map_err(|_| self.err(at, "GLOBAL: the name is not UTF-8"))?;
        self.pos += n + 1;
        Ok(s)
    }

    fn text(&mut self, n: usize, at: usize) -> Res<V> {
        let b = self.take(n)?;
        let s = std::str::from_utf8(b).map_err(|_| self.err(at, "a string is not UTF-8"))?;
        Ok(V::Str(s.into()))
    }

    fn pop(&mut self, at: usize, op: &str) -> Res<V> {
        let floor = self.marks.last().copied().unwrap_or(0);
        if self.stack.len() <= floor {
            return Err(self.err(at, format!("{op} on an empty stack")));
        }
        self.stack
            .pop()
            .ok_or_else(|| self.err(at, format!("{op} on an empty stack")))
    }

    /// The items above the last MARK, which is removed.
    fn pop_mark(&mut self, at: usize, op: &str) -> Res<Vec<V>> {
        let m = self
            .marks
            .pop()
            .ok_or_else(|| self.err(at, format!("{op} without a MARK")))?;
        if m > self.stack.len() {
            return Err(self.err(at, format!("{op}: the stack shrank below its MARK")));
        }
        Ok(self.stack.split_off(m))
    }

    fn top(&mut self, at: usize, op: &str) -> Res<&mut V> {
        let floor = self.marks.last().copied().unwrap_or(0);
        if self.stack.len() <= floor {
            return Err(self.err(at, format!("{op} on an empty stack")));
        }
        let e = self.err(at, format!("{op} on an empty stack"));
        self.stack.last_mut().ok_or(e)
    }

    /// The depth of a container holding `items`, refused beyond [`MAX_DEPTH`].
    fn depth_of<'v>(
        &self,
        at: usize,
        items: impl Iterator<Item = &'v V>,
        at_least: u32,
    ) -> Res<u32> {
        let d = items.map(|v| v.depth() + 1).fold(at_least.max(1), u32::max);
        if d > MAX_DEPTH {
            return Err(self.err(at, format!("values nested deeper than {MAX_DEPTH}")));
        }
        Ok(d)
    }

    fn tuple(&self, at: usize, items: Vec<V>) -> Res<V> {
        let d = self.depth_of(at, items.iter(), 1)?;
        Ok(V::Tuple(Rc::new(items), d))
    }

    fn get(&self, at: usize, key: u32) -> Res<V> {
        self.memo
            .get(&key)
            .cloned()
            .ok_or_else(|| self.err(at, format!("memo entry {key} read before it was written")))
    }

    fn put(&mut self, at: usize, key: u32) -> Res<()> {
        let v = self
            .stack
            .last()
            .cloned()
            .ok_or_else(|| self.err(at, "memoising an empty stack"))?;
        self.memo.insert(key, v);
        Ok(())
    }

    fn set_items(&mut self, at: usize, op: &str, items: Vec<V>) -> Res<()> {
        if !items.len().is_multiple_of(2) {
            return Err(self.err(at, format!("{op}: an odd number of keys and values")));
        }
        let top_depth = self.top(at, op)?.depth();
        let depth = self.depth_of(at, items.iter(), top_depth)?;
        let dict = self.top(at, op)?;
        let V::Dict(d, dd) = dict else {
            let k = dict.kind();
            return Err(self.err(at, format!("{op} on {k}, a dict expected")));
        };
        *dd = depth;
        let d = Rc::make_mut(d);
        let mut it = items.into_iter();
        while let (Some(k), Some(v)) = (it.next(), it.next()) {
            d.push((k, v));
        }
        Ok(())
    }

    fn append(&mut self, at: usize, op: &str, items: Vec<V>) -> Res<()> {
        let top_depth = self.top(at, op)?.depth();
        let depth = self.depth_of(at, items.iter(), top_depth)?;
        let list = self.top(at, op)?;
        let V::List(l, ld) = list else {
            let k = list.kind();
            return Err(self.err(at, format!("{op} on {k}, a list expected")));
        };
        *ld = depth;
        Rc::make_mut(l).extend(items);
        Ok(())
    }

    /// `callable(*args)` for the few callables a state dict names.
    fn reduce(&self, at: usize, f: V, args: V) -> Res<V> {
        let V::Global(module, name) = &f else {
            return Err(self.err(at, format!("REDUCE of {}, a global expected", f.kind())));
        };
        let V::Tuple(args, _) = args else {
            return Err(self.err(
                at,
                format!(
                    "REDUCE: the arguments of {module}.{name} are {}, a tuple expected",
                    args.kind()
                ),
            ));
        };
        match (&**module, &**name) {
            ("collections", "OrderedDict") if args.is_empty() => Ok(V::Dict(Rc::default(), 1)),
            ("torch._utils", "_rebuild_tensor_v2") | ("torch._utils", "_rebuild_tensor") => {
                self.rebuild_tensor(at, &args)
            }
            // A saved nn.Parameter: its tensor (requires_grad and hooks do not matter here).
            ("torch._utils", "_rebuild_parameter") => match args.first() {
                Some(t @ V::Tensor(_)) => Ok(t.clone()),
                _ => Err(self.err(at, "_rebuild_parameter without a tensor")),
            },
            _ => Err(self.err(
                at,
                format!(
                    "{module}.{name} is not part of a state dict of tensors (only \
                     collections.OrderedDict and torch._utils._rebuild_tensor_v2 are run)"
                ),
            )),
        }
    }

    fn rebuild_tensor(&self, at: usize, args: &[V]) -> Res<V> {
        let bad = |msg: &str| self.err(at, format!("_rebuild_tensor_v2: {msg}"));
        let ints = |v: &V, what: &str| -> Res<Vec<u64>> {
            let V::Tuple(t, _) = v else {
                return Err(bad(&format!("{what} is {}, a tuple expected", v.kind())));
            };
            t.iter()
                .map(|x| match x {
                    V::Int(i) => u64::try_from(*i).map_err(|_| bad(&format!("{what} {i}"))),
                    other => Err(bad(&format!("{what} holds {}", other.kind()))),
                })
                .collect()
        };
        let [V::Storage(s), V::Int(off), size, stride, ..] = args else {
            return Err(bad("expected (storage, offset, size, stride, ...)"));
        };
        let offset = u64::try_from(*off).map_err(|_| bad(&format!("offset {off}")))?;
        let (size, stride) = (ints(size, "size")?, ints(stride, "stride")?);
        if size.len() != stride.len() {
            return Err(bad(&format!(
                "size {size:?} and stride {stride:?} differ in length"
            )));
        }
        Ok(V::Tensor(Rc::new(TensorRef {
            storage: s.clone(),
            offset,
            size,
            stride,
        })))
    }

    /// BINPERSID: `('storage', torch.XStorage, key, location, numel[, view])`.
    fn persistent(&self, at: usize, pid: V) -> Res<V> {
        let bad = |msg: String| self.err(at, format!("persistent id: {msg}"));
        let V::Tuple(t, _) = &pid else {
            return Err(bad(format!("{}, a tuple expected", pid.kind())));
        };
        match t.as_slice() {
            [V::Str(tag), V::Global(_, class), V::Str(key), _, V::Int(n), ..]
                if &**tag == "storage" =>
            {
                let elem = Elem::of(class)
                    .ok_or_else(|| bad(format!("storage type {class} is not supported")))?;
                let numel = u64::try_from(*n).map_err(|_| bad(format!("element count {n}")))?;
                Ok(V::Storage(Rc::new(StorageRef {
                    key: key.to_string(),
                    elem,
                    numel,
                })))
            }
            _ => Err(bad(
                "expected ('storage', torch.XStorage, key, location, numel, ...)".into(),
            )),
        }
    }

    fn run(&mut self) -> Res<V> {
        loop {
            let at = self.pos;
            let op = self.u8()?;
            match op {
                // PROTO n
                0x80 => {
                    let p = self.u8()?;
                    if p > 5 {
                        return Err(self.err(at, format!("pickle protocol {p}")));
                    }
                }
                // FRAME n: framing only (protocol 4).
                0x95 => {
                    self.u64()?;
                }
                b'.' => {
                    let v = self.pop(at, "STOP")?;
                    if !self.marks.is_empty() {
                        return Err(self.err(at, "STOP with an open MARK"));
                    }
                    return Ok(v);
                }
                b'(' => self.marks.push(self.stack.len()),
                b'}' => self.stack.push(V::Dict(Rc::default(), 1)),
                b']' => self.stack.push(V::List(Rc::default(), 1)),
                b')' => self.stack.push(V::Tuple(Rc::default(), 1)),
                b'N' => self.stack.push(V::None),
                0x88 => self.stack.push(V::Bool(true)),
                0x89 => self.stack.push(V::Bool(false)),
                // BINPUT, LONG_BINPUT, MEMOIZE
                b'q' => {
                    let k = self.u8()? as u32;
                    self.put(at, k)?;
                }
                b'r' => {
                    let k = self.u32()?;
                    self.put(at, k)?;
                }
                0x94 => {
                    let k = self.memo.len() as u32;
                    self.put(at, k)?;
                }
                // BINGET, LONG_BINGET
                b'h' => {
                    let k = self.u8()? as u32;
                    let v = self.get(at, k)?;
                    self.stack.push(v);
                }
                b'j' => {
                    let k = self.u32()?;
                    let v = self.get(at, k)?;
                    self.stack.push(v);
                }
                // BININT (signed 32), BININT1, BININT2 (unsigned)
                b'J' => {
                    let v = self.u32()? as i32;
                    self.stack.push(V::Int(v as i128));
                }
                b'K' => {
                    let v = self.u8()?;
                    self.stack.push(V::Int(v as i128));
                }
                b'M' => {
                    let b = self.take(2)?;
                    self.stack
                        .push(V::Int(u16::from_le_bytes([b[0], b[1]]) as i128));
                }
                // LONG1: n bytes of little-endian two's complement.
                0x8a => {
                    let n = self.u8()? as usize;
                    if n > 16 {
                        return Err(self.err(at, format!("LONG1 of {n} bytes (at most 16 read)")));
                    }
                    let b = self.take(n)?;
                    let mut buf = [0u8; 16];
                    buf[..n].copy_from_slice(b);
                    if n > 0 && b[n - 1] & 0x80 != 0 {
                        buf[n..].fill(0xff);
                    }
                    self.stack.push(V::Int(i128::from_le_bytes(buf)));
                }
                // BINFLOAT: a big-endian f64.
                b'G' => {
                    self.take(8)?;
                    self.stack.push(V::Float);
                }
                // BINUNICODE, SHORT_BINUNICODE, BINUNICODE8, BINSTRING, SHORT_BINSTRING
                b'X' | b'T' => {
                    let n = self.u32()? as usize;
                    let v = self.text(n, at)?;
                    self.stack.push(v);
                }
                0x8c | b'U' => {
                    let n = self.u8()? as usize;
                    let v = self.text(n, at)?;
                    self.stack.push(v);
                }
                0x8d => {
                    let n = usize::try_from(self.u64()?).unwrap_or(usize::MAX);
                    let v = self.text(n, at)?;
                    self.stack.push(v);
                }
                // GLOBAL "module\nname\n", STACK_GLOBAL
                b'c' => {
                    let module = self.line(at)?;
                    let name = self.line(at)?;
                    self.stack.push(V::Global(module.into(), name.into()));
                }
                0x93 => {
                    let name = self.pop(at, "STACK_GLOBAL")?;
                    let module = self.pop(at, "STACK_GLOBAL")?;
                    match (module, name) {
                        (V::Str(m), V::Str(n)) => self.stack.push(V::Global(m, n)),
                        _ => return Err(self.err(at, "STACK_GLOBAL of non-strings")),
                    }
                }
                b'R' | 0x81 => {
                    let args = self.pop(at, "REDUCE")?;
                    let f = self.pop(at, "REDUCE")?;
                    let v = self.reduce(at, f, args)?;
                    self.stack.push(v);
                }
                // BUILD: the state of an OrderedDict is its `_metadata`, of no use here.
                b'b' => {
                    self.pop(at, "BUILD")?;
                    self.top(at, "BUILD")?;
                }
                b'Q' => {
                    let pid = self.pop(at, "BINPERSID")?;
                    let v = self.persistent(at, pid)?;
                    self.stack.push(v);
                }
                b't' => {
                    let items = self.pop_mark(at, "TUPLE")?;
                    let v = self.tuple(at, items)?;
                    self.stack.push(v);
                }
                0x85..=0x87 => {
                    let n = (op - 0x84) as usize;
                    let mut items = Vec::with_capacity(n);
                    for _ in 0..n {
                        items.push(self.pop(at, "TUPLEn")?);
                    }
                    items.reverse();
                    let v = self.tuple(at, items)?;
                    self.stack.push(v);
                }
                b's' => {
                    let v = self.pop(at, "SETITEM")?;
                    let k = self.pop(at, "SETITEM")?;
                    self.set_items(at, "SETITEM", vec![k, v])?;
                }
                b'u' => {
                    let items = self.pop_mark(at, "SETITEMS")?;
                    self.set_items(at, "SETITEMS", items)?;
                }
                b'a' => {
                    let v = self.pop(at, "APPEND")?;
                    self.append(at, "APPEND", vec![v])?;
                }
                b'e' => {
                    let items = self.pop_mark(at, "APPENDS")?;
                    self.append(at, "APPENDS", items)?;
                }
                b'0' => {
                    self.pop(at, "POP")?;
                }
                b'1' => {
                    self.pop_mark(at, "POP_MARK")?;
                }
                b'2' => {
                    let v = self.top(at, "DUP")?.clone();
                    self.stack.push(v);
                }
                other => {
                    return Err(self.err(
                        at,
                        format!("opcode 0x{other:02x} is not one a legacy state dict uses"),
                    ))
                }
            }
        }
    }
}

/// Runs one pickle at `pos`: (its value, the position after it).
fn unpickle(bytes: &[u8], pos: usize, what: &str, part: &str) -> Res<(V, usize)> {
    let mut m = Machine {
        bytes,
        pos,
        what,
        part,
        stack: vec![],
        marks: vec![],
        memo: BTreeMap::new(),
    };
    let v = m.run()?;
    Ok((v, m.pos))
}

/// The float tensors of a legacy `torch.save` state dict, contiguous in row-major order
/// (the file's strides applied), by name; tensors of integer storages (BatchNorm's
/// `num_batches_tracked`) are left out. `what` names the file in errors.
pub fn parse(bytes: &[u8], what: &str) -> Res<BTreeMap<String, HostTensor>> {
    if bytes.starts_with(b"PK\x03\x04") {
        return Err(format!(
            "{what}: a zip archive (PyTorch ≥ 1.6 format), not the legacy format read here"
        ));
    }
    let (magic, pos) = unpickle(bytes, 0, what, "magic number")?;
    if !matches!(magic, V::Int(MAGIC)) {
        return Err(format!(
            "{what}: not a legacy PyTorch file (the first pickle is {}, the magic number 0x{MAGIC:x} expected)",
            match magic {
                V::Int(i) => format!("the int {i}"),
                other => other.kind().to_string(),
            }
        ));
    }
    let (proto, pos) = unpickle(bytes, pos, what, "protocol version")?;
    if !matches!(proto, V::Int(PROTOCOL_VERSION)) {
        let got = match proto {
            V::Int(i) => i.to_string(),
            other => other.kind().to_string(),
        };
        return Err(format!(
            "{what}: protocol version {got}, {PROTOCOL_VERSION} expected"
        ));
    }
    let (sys, pos) = unpickle(bytes, pos, what, "system information")?;
    if let V::Dict(d, _) = &sys {
        for (k, v) in d.iter() {
            if matches!(k, V::Str(s) if &**s == "little_endian") && !matches!(v, V::Bool(true)) {
                return Err(format!(
                    "{what}: saved on a big-endian machine (only little-endian is read)"
                ));
            }
        }
    } else {
        return Err(format!(
            "{what}: the system information is {}, a dict expected",
            sys.kind()
        ));
    }
    let (obj, pos) = unpickle(bytes, pos, what, "state dict")?;
    let (keys, mut pos) = unpickle(bytes, pos, what, "storage keys")?;
    let V::List(keys, _) = keys else {
        return Err(format!(
            "{what}: the storage keys are {}, a list of strings expected",
            keys.kind()
        ));
    };
    // Each storage: u64 element count, then its elements.
    let mut storages: BTreeMap<&str, &[u8]> = BTreeMap::new();
    let mut sizes: BTreeMap<String, (u64, Elem)> = BTreeMap::new();
    let V::Dict(entries, _) = &obj else {
        return Err(format!(
            "{what}: the saved object is {}, a state dict (a dict of tensors) expected",
            obj.kind()
        ));
    };
    let mut tensors = vec![];
    for (k, v) in entries.iter() {
        let V::Str(name) = k else {
            return Err(format!(
                "{what}: a state dict key is {}, a string expected",
                k.kind()
            ));
        };
        let V::Tensor(t) = v else {
            return Err(format!(
                "{what}: `{name}` is {}, a tensor expected",
                v.kind()
            ));
        };
        let s = &t.storage;
        if let Some(&(n, e)) = sizes.get(&s.key) {
            if n != s.numel || e != s.elem {
                return Err(format!(
                    "{what}: storage {} is named with two sizes or types",
                    s.key
                ));
            }
        }
        sizes.insert(s.key.clone(), (s.numel, s.elem));
        tensors.push((name.clone(), t.clone()));
    }
    for key in keys.iter() {
        let V::Str(key) = key else {
            return Err(format!(
                "{what}: a storage key is {}, a string expected",
                key.kind()
            ));
        };
        let head = bytes.get(pos..pos + 8).ok_or_else(|| {
            format!("{what}: truncated at byte {pos}: the element count of storage {key}")
        })?;
        let numel = u64::from_le_bytes(head.try_into().unwrap_or_default());
        pos += 8;
        // A storage no tensor uses still has to be stepped over: its type is not known, so
        // only storages the state dict names can be, and any other is an error.
        let Some(&(expect, elem)) = sizes.get(&**key) else {
            return Err(format!(
                "{what}: storage {key} is not used by any tensor of the state dict"
            ));
        };
        if numel != expect {
            return Err(format!(
                "{what}: storage {key} holds {numel} elements, the state dict says {expect}"
            ));
        }
        let len = usize::try_from(numel)
            .ok()
            .and_then(|n| n.checked_mul(elem.size()))
            .filter(|&l| pos.checked_add(l).is_some_and(|e| e <= bytes.len()))
            .ok_or_else(|| {
                format!(
                    "{what}: truncated at byte {pos}: storage {key} needs {numel} elements of {} bytes, {} bytes left",
                    elem.size(),
                    bytes.len() - pos
                )
            })?;
        storages.insert(key, &bytes[pos..pos + len]);
        pos += len;
    }
    if pos != bytes.len() {
        return Err(format!(
            "{what}: {} bytes after the last storage",
            bytes.len() - pos
        ));
    }
    let mut out = BTreeMap::new();
    for (name, t) in tensors {
        let s = &t.storage;
        if !s.elem.is_float() {
            continue;
        }
        let raw = storages.get(s.key.as_str()).ok_or_else(|| {
            format!(
                "{what}: `{name}` reads storage {}, which is not in the file",
                s.key
            )
        })?;
        out.insert(name.to_string(), gather(&t, raw, &name, what)?);
    }
    Ok(out)
}

/// The tensor's elements in row-major order, from its storage through offset and strides.
fn gather(t: &TensorRef, raw: &[u8], name: &str, what: &str) -> Res<HostTensor> {
    let numel = t
        .size
        .iter()
        .try_fold(1u64, |a, &d| a.checked_mul(d))
        .ok_or_else(|| format!("{what}: `{name}` has an overflowing size {:?}", t.size))?;
    // A state dict's tensors view at most their storage's elements (no stride-0 expansion),
    // which also bounds what a crafted size can make us allocate.
    if numel > t.storage.numel {
        return Err(format!(
            "{what}: `{name}` (size {:?}) has more elements than its storage's {}",
            t.size, t.storage.numel
        ));
    }
    let shape: Vec<usize> = t.size.iter().map(|&d| d as usize).collect();
    if numel == 0 {
        return Ok(HostTensor {
            shape,
            data: vec![],
        });
    }
    // The last element read must lie inside the storage.
    let last = t
        .size
        .iter()
        .zip(&t.stride)
        .try_fold(t.offset, |a, (&d, &s)| {
            (d - 1).checked_mul(s).and_then(|x| a.checked_add(x))
        });
    if last.is_none_or(|l| l >= t.storage.numel) {
        return Err(format!(
            "{what}: `{name}` (size {:?}, stride {:?}, offset {}) reaches beyond its storage of {} elements",
            t.size, t.stride, t.offset, t.storage.numel
        ));
    }
    let e = t.storage.elem;
    let read = |i: usize| -> f32 {
        let b = &raw[i * e.size()..(i + 1) * e.size()];
        match e {
            Elem::F32 => f32::from_le_bytes([b[0], b[1], b[2], b[3]]),
            Elem::F64 => f64::from_le_bytes(b.try_into().unwrap_or_default()) as f32,
            Elem::F16 => half::f16::from_bits(u16::from_le_bytes([b[0], b[1]])).to_f32(),
            _ => 0.0,
        }
    };
    let mut data = Vec::with_capacity(numel as usize);
    let mut idx = vec![0u64; t.size.len()];
    for _ in 0..numel {
        let at = t.offset + idx.iter().zip(&t.stride).map(|(i, s)| i * s).sum::<u64>();
        data.push(read(at as usize));
        for d in (0..idx.len()).rev() {
            idx[d] += 1;
            if idx[d] < t.size[d] {
                break;
            }
            idx[d] = 0;
        }
    }
    Ok(HostTensor { shape, data })
}

/// Writes a legacy `torch.save` file of the given f32 tensors (with strides, to test the
/// reader's gather) the way PyTorch 1.x lays it out: protocol-2 pickles, an OrderedDict
/// with `_metadata`, memoised globals, one storage per tensor, and `num_batches_tracked`-
/// style long tensors for `longs`.
#[cfg(test)]
pub(crate) mod writer {
    /// One tensor: name, storage elements, size, stride, offset.
    pub struct Entry<'a> {
        pub name: &'a str,
        pub storage: Vec<f32>,
        pub size: Vec<u64>,
        pub stride: Vec<u64>,
        pub offset: u64,
    }

    struct P {
        out: Vec<u8>,
        memo: u32,
    }

    impl P {
        fn put(&mut self) {
            if self.memo < 256 {
                self.out.extend([b'q', self.memo as u8]);
            } else {
                self.out.push(b'r');
                self.out.extend(self.memo.to_le_bytes());
            }
            self.memo += 1;
        }
        fn int(&mut self, v: u64) {
            if v < 256 {
                self.out.extend([b'K', v as u8]);
            } else if v < 65536 {
                self.out.push(b'M');
                self.out.extend((v as u16).to_le_bytes());
            } else if v < 1 << 31 {
                self.out.push(b'J');
                self.out.extend((v as u32).to_le_bytes());
            } else {
                // LONG1: 8 bytes and a zero sign byte.
                self.out.extend([0x8a, 9]);
                self.out.extend(v.to_le_bytes());
                self.out.push(0);
            }
        }
        fn str(&mut self, s: &str) {
            self.out.push(b'X');
            self.out.extend((s.len() as u32).to_le_bytes());
            self.out.extend(s.as_bytes());
            self.put();
        }
        fn global(&mut self, m: &str, n: &str) -> u32 {
            self.out.push(b'c');
            self.out.extend(m.as_bytes());
            self.out.push(b'\n');
            self.out.extend(n.as_bytes());
            self.out.push(b'\n');
            let k = self.memo;
            self.put();
            k
        }
        fn get(&mut self, k: u32) {
            if k < 256 {
                self.out.extend([b'h', k as u8]);
            } else {
                self.out.push(b'j');
                self.out.extend(k.to_le_bytes());
            }
        }
        fn tuple(&mut self, ints: &[u64]) {
            match ints.len() {
                0 => self.out.push(b')'),
                1 => {
                    self.int(ints[0]);
                    self.out.push(0x85);
                }
                _ => {
                    self.out.push(b'(');
                    for &i in ints {
                        self.int(i);
                    }
                    self.out.push(b't');
                }
            }
            self.put();
        }
    }

    pub fn legacy_pth(entries: &[Entry], longs: &[&str]) -> Vec<u8> {
        let mut p = P {
            out: vec![],
            memo: 0,
        };
        // Magic number (LONG1), protocol version, system information.
        p.out.extend([0x80, 2, 0x8a, 10]);
        p.out.extend(&super::MAGIC.to_le_bytes()[..10]);
        p.out.push(b'.');
        p.out.extend([0x80, 2, b'M']);
        p.out.extend(1001u16.to_le_bytes());
        p.out.push(b'.');
        let mut sys = P {
            out: vec![0x80, 2, b'}'],
            memo: 0,
        };
        sys.put();
        sys.out.push(b'(');
        sys.str("protocol_version");
        sys.int(1001);
        sys.str("little_endian");
        sys.out.push(0x88);
        sys.out.extend([b'u', b'.']);
        p.out.extend(sys.out);
        // The state dict.
        let mut d = P {
            out: vec![0x80, 2],
            memo: 0,
        };
        let od = d.global("collections", "OrderedDict");
        d.out.push(b')');
        d.out.push(b'R');
        d.put();
        d.out.push(b'(');
        let mut rebuild = None;
        let mut classes = [None, None];
        let mut keys = vec![];
        let mut bodies: Vec<Vec<u8>> = vec![];
        let all: Vec<(&str, bool)> = entries
            .iter()
            .map(|e| (e.name, true))
            .chain(longs.iter().map(|&l| (l, false)))
            .collect();
        for (i, &(name, float)) in all.iter().enumerate() {
            d.str(name);
            match rebuild {
                None => rebuild = Some(d.global("torch._utils", "_rebuild_tensor_v2")),
                Some(k) => d.get(k),
            }
            d.out.push(b'(');
            d.out.push(b'(');
            d.str("storage");
            let c = &mut classes[float as usize];
            match *c {
                None => {
                    *c = Some(d.global("torch", if float { "FloatStorage" } else { "LongStorage" }))
                }
                Some(k) => d.get(k),
            }
            let key = format!("{}", 1000 + i);
            d.str(&key);
            d.str("cpu");
            let (numel, size, stride, off) = if float {
                let e = &entries[i];
                (
                    e.storage.len() as u64,
                    e.size.clone(),
                    e.stride.clone(),
                    e.offset,
                )
            } else {
                (1, vec![], vec![], 0)
            };
            d.int(numel);
            d.out.push(b'N');
            d.out.push(b't');
            d.put();
            d.out.push(b'Q');
            d.int(off);
            d.tuple(&size);
            d.tuple(&stride);
            d.out.push(0x89);
            d.get(od);
            d.out.push(b')');
            d.out.push(b'R');
            d.put();
            d.out.push(b't');
            d.put();
            d.out.push(b'R');
            d.put();
            let mut body = numel.to_le_bytes().to_vec();
            if float {
                body.extend(entries[i].storage.iter().flat_map(|v| v.to_le_bytes()));
            } else {
                body.extend(7i64.to_le_bytes());
            }
            keys.push(key);
            bodies.push(body);
        }
        d.out.push(b'u');
        // `_metadata`, set by BUILD.
        d.out.push(b'}');
        d.put();
        d.out.push(b'(');
        d.str("");
        d.out.push(b'}');
        d.put();
        d.str("version");
        d.int(1);
        d.out.push(b's');
        d.out.push(b'u');
        d.out.push(b'b');
        d.out.push(b'.');
        p.out.extend(d.out);
        // Storage keys (sorted, as torch.save writes them), then the storages.
        let mut order: Vec<usize> = (0..keys.len()).collect();
        order.sort_by(|&a, &b| keys[a].cmp(&keys[b]));
        let mut k = P {
            out: vec![0x80, 2, b']'],
            memo: 0,
        };
        k.put();
        k.out.push(b'(');
        for &i in &order {
            k.str(&keys[i]);
        }
        k.out.extend([b'e', b'.']);
        p.out.extend(k.out);
        for &i in &order {
            p.out.extend(&bodies[i]);
        }
        p.out
    }
}
