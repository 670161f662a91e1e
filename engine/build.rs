//! Compiles every `kernels/*.comp` to SPIR-V with glslang, reflects it, and writes one
//! deterministic module (`$OUT_DIR/kernels.rs`) holding each kernel's SPIR-V and layout.
//!
//! Reflection: descriptor bindings and the push-constant range come from rspirv-reflect;
//! what it does not expose (per-binding read/write access from NonWritable/NonReadable,
//! push-constant member offsets, specialization constants, spec-constant workgroup sizes)
//! is read from the same module with rspirv. All compile and reflection errors of all
//! kernels are reported together, as `kernels/FILE:LINE: message`, before the build fails.
//!
//! Variants: a kernel file may declare `// @variant SUFFIX: NAME=VALUE NAME=VALUE` lines;
//! each becomes an extra kernel `FILE_SUFFIX` compiled with those defines.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use glslang::include::{IncludeHandler, IncludeResult, IncludeType};
use glslang::{
    CompilerOptions, ShaderInput, ShaderSource, ShaderStage, SourceLanguage, SpirvVersion, Target,
    VulkanVersion,
};
use rspirv::dr::{Instruction, Module, Operand};
use rspirv::spirv::{BuiltIn, Decoration, Op, StorageClass};

struct SharedIncludes {
    dir: PathBuf,
    seen: Vec<PathBuf>,
}

impl IncludeHandler for SharedIncludes {
    fn include(
        &mut self,
        _ty: IncludeType,
        header_name: &str,
        _includer_name: &str,
        _include_depth: usize,
    ) -> Option<IncludeResult> {
        let path = self.dir.join(header_name);
        let data = std::fs::read_to_string(&path).ok()?;
        self.seen.push(path);
        Some(IncludeResult {
            name: format!("kernels/shared/{header_name}"),
            data,
        })
    }
}

struct Variant {
    suffix: String,
    defines: Vec<(String, String)>,
}

fn parse_variants(src: &str, file: &str, errors: &mut Vec<String>) -> Vec<Variant> {
    let mut out = vec![Variant {
        suffix: String::new(),
        defines: vec![],
    }];
    for (i, line) in src.lines().enumerate() {
        let Some(rest) = line.trim().strip_prefix("// @variant ") else {
            continue;
        };
        let Some((suffix, defs)) = rest.split_once(':') else {
            errors.push(format!(
                "kernels/{file}:{}: expected `// @variant SUFFIX: NAME=VALUE ...`",
                i + 1
            ));
            continue;
        };
        let mut defines = vec![];
        for d in defs.split_whitespace() {
            match d.split_once('=') {
                Some((k, v)) => defines.push((k.to_string(), v.to_string())),
                None => defines.push((d.to_string(), "1".to_string())),
            }
        }
        out.push(Variant {
            suffix: suffix.trim().to_string(),
            defines,
        });
    }
    out
}

/// glslang names the main source string `0`; put the file name back.
fn locate_errors(log: &str, file: &str) -> Vec<String> {
    log.lines()
        .filter(|l| l.starts_with("ERROR:"))
        .map(|l| {
            let l = l.trim_start_matches("ERROR:").trim();
            if let Some(rest) = l.strip_prefix("0:") {
                format!("kernels/{file}:{rest}")
            } else {
                l.to_string()
            }
        })
        .collect()
}

#[derive(Default)]
struct Reflected {
    bindings: Vec<(String, u32, u32, u32, &'static str)>, // name, set, binding, vk type, access
    push_size: u32,
    push_fields: Vec<(String, u32, u32)>,
    spec: Vec<(String, u32, u32)>,
    local_size: [u32; 3],
    local_size_spec: [Option<u32>; 3],
}

fn names(module: &Module) -> BTreeMap<u32, String> {
    let mut m = BTreeMap::new();
    for i in &module.debug_names {
        if i.class.opcode == Op::Name {
            if let (Some(Operand::IdRef(id)), Some(Operand::LiteralString(s))) =
                (i.operands.first(), i.operands.get(1))
            {
                m.insert(*id, s.clone());
            }
        }
    }
    m
}

fn member_names(module: &Module, ty: u32) -> BTreeMap<u32, String> {
    let mut m = BTreeMap::new();
    for i in &module.debug_names {
        if i.class.opcode == Op::MemberName {
            if let (
                Some(Operand::IdRef(id)),
                Some(Operand::LiteralBit32(idx)),
                Some(Operand::LiteralString(s)),
            ) = (i.operands.first(), i.operands.get(1), i.operands.get(2))
            {
                if *id == ty {
                    m.insert(*idx, s.clone());
                }
            }
        }
    }
    m
}

fn decorations_of(module: &Module, id: u32) -> Vec<&Instruction> {
    module
        .annotations
        .iter()
        .filter(|i| {
            i.class.opcode == Op::Decorate && i.operands.first() == Some(&Operand::IdRef(id))
        })
        .collect()
}

fn member_decorations(module: &Module, ty: u32, deco: Decoration) -> BTreeMap<u32, Vec<Operand>> {
    let mut m = BTreeMap::new();
    for i in &module.annotations {
        if i.class.opcode == Op::MemberDecorate
            && i.operands.first() == Some(&Operand::IdRef(ty))
            && i.operands.get(2) == Some(&Operand::Decoration(deco))
        {
            if let Some(Operand::LiteralBit32(idx)) = i.operands.get(1) {
                m.insert(*idx, i.operands[3..].to_vec());
            }
        }
    }
    m
}

fn def(module: &Module, id: u32) -> Option<&Instruction> {
    module
        .types_global_values
        .iter()
        .find(|i| i.result_id == Some(id))
}

/// Byte size of a push-constant member type (scalars, vectors, arrays with ArrayStride).
fn type_size(module: &Module, ty: u32) -> Result<u32, String> {
    let i = def(module, ty).ok_or("undefined type")?;
    match i.class.opcode {
        Op::TypeInt | Op::TypeFloat => match i.operands.first() {
            Some(Operand::LiteralBit32(bits)) => Ok(bits / 8),
            _ => Err("bad scalar".into()),
        },
        Op::TypeVector => match (i.operands.first(), i.operands.get(1)) {
            (Some(Operand::IdRef(c)), Some(Operand::LiteralBit32(n))) => {
                Ok(type_size(module, *c)? * n)
            }
            _ => Err("bad vector".into()),
        },
        Op::TypeArray => {
            let len = match i.operands.get(1) {
                Some(Operand::IdRef(l)) => match def(module, *l).and_then(|c| c.operands.first()) {
                    Some(Operand::LiteralBit32(v)) => *v,
                    _ => return Err("array length is not a literal constant".into()),
                },
                _ => return Err("bad array".into()),
            };
            let stride = decorations_of(module, ty)
                .iter()
                .find_map(|d| match (d.operands.get(1), d.operands.get(2)) {
                    (
                        Some(Operand::Decoration(Decoration::ArrayStride)),
                        Some(Operand::LiteralBit32(s)),
                    ) => Some(*s),
                    _ => None,
                })
                .ok_or("array without ArrayStride")?;
            Ok(stride * len)
        }
        op => Err(format!("unsupported push-constant member type {op:?}")),
    }
}

fn reflect(words: &[u32]) -> Result<Reflected, String> {
    let module = rspirv::dr::load_words(words).map_err(|e| format!("SPIR-V parse: {e}"))?;
    let names = names(&module);
    let refl = rspirv_reflect::Reflection::new(module.clone());
    let mut out = Reflected::default();

    let sets = refl
        .get_descriptor_sets()
        .map_err(|e| format!("descriptor reflection: {e:?}"))?;
    // Map (set, binding) -> variable id, to read access decorations rspirv-reflect ignores.
    let mut var_of = BTreeMap::new();
    for i in &module.types_global_values {
        if i.class.opcode != Op::Variable {
            continue;
        }
        let Some(id) = i.result_id else { continue };
        let (mut set, mut binding) = (None, None);
        for d in decorations_of(&module, id) {
            match (d.operands.get(1), d.operands.get(2)) {
                (
                    Some(Operand::Decoration(Decoration::DescriptorSet)),
                    Some(Operand::LiteralBit32(v)),
                ) => set = Some(*v),
                (
                    Some(Operand::Decoration(Decoration::Binding)),
                    Some(Operand::LiteralBit32(v)),
                ) => binding = Some(*v),
                _ => {}
            }
        }
        if let (Some(s), Some(b)) = (set, binding) {
            var_of.insert((s, b), (id, i.result_type));
        }
    }
    for (set, bs) in &sets {
        for (binding, info) in bs {
            let (var, ptr_ty) = var_of
                .get(&(*set, *binding))
                .copied()
                .ok_or(format!("binding {set}.{binding} has no variable"))?;
            let name = names.get(&var).cloned().unwrap_or_default();
            if name.is_empty() {
                return Err(format!(
                    "binding {set}.{binding} ({}) has no instance name: name every block instance",
                    info.name
                ));
            }
            // Pointer -> block struct; access is the meet over all members.
            let block = ptr_ty
                .and_then(|p| def(&module, p))
                .and_then(|p| match p.operands.get(1) {
                    Some(Operand::IdRef(t)) => Some(*t),
                    _ => None,
                })
                .ok_or(format!("binding {name}: cannot resolve its type"))?;
            let nmembers = def(&module, block)
                .map(|b| b.operands.len() as u32)
                .unwrap_or(0);
            let var_decos: Vec<_> = decorations_of(&module, var)
                .iter()
                .filter_map(|d| match d.operands.get(1) {
                    Some(Operand::Decoration(x)) => Some(*x),
                    _ => None,
                })
                .collect();
            let nw = member_decorations(&module, block, Decoration::NonWritable).len() as u32;
            let nr = member_decorations(&module, block, Decoration::NonReadable).len() as u32;
            // Uniform texel buffers (descriptor type 4) are read-only by definition.
            let access = if info.ty.0 == 4
                || var_decos.contains(&Decoration::NonWritable)
                || (nmembers > 0 && nw == nmembers)
            {
                "Access::Read"
            } else if var_decos.contains(&Decoration::NonReadable)
                || (nmembers > 0 && nr == nmembers)
            {
                "Access::Write"
            } else {
                "Access::ReadWrite"
            };
            out.bindings.push((name, *set, *binding, info.ty.0, access));
        }
    }

    if let Some(pc) = refl
        .get_push_constant_range()
        .map_err(|e| format!("push-constant reflection: {e:?}"))?
    {
        out.push_size = pc.offset + pc.size;
        for i in &module.types_global_values {
            if i.class.opcode == Op::Variable
                && i.operands.first() == Some(&Operand::StorageClass(StorageClass::PushConstant))
            {
                let block = i
                    .result_type
                    .and_then(|p| def(&module, p))
                    .and_then(|p| match p.operands.get(1) {
                        Some(Operand::IdRef(t)) => Some(*t),
                        _ => None,
                    })
                    .ok_or("push constants: cannot resolve block type")?;
                let mnames = member_names(&module, block);
                let offsets = member_decorations(&module, block, Decoration::Offset);
                let bdef = def(&module, block).ok_or("push constants: no block")?;
                for (idx, op) in bdef.operands.iter().enumerate() {
                    let Operand::IdRef(mty) = op else { continue };
                    let idx = idx as u32;
                    let off = match offsets.get(&idx).and_then(|o| o.first()) {
                        Some(Operand::LiteralBit32(o)) => *o,
                        _ => return Err(format!("push constant member {idx} has no offset")),
                    };
                    let size = type_size(&module, *mty)?;
                    out.push_fields.push((
                        mnames.get(&idx).cloned().unwrap_or_default(),
                        off,
                        size,
                    ));
                }
            }
        }
    }

    let (x, y, z) = refl
        .get_compute_group_size()
        .ok_or("no LocalSize execution mode (is this a compute shader?)")?;
    out.local_size = [x, y, z];

    // Specialization constants, and which of them set the workgroup size.
    let mut spec_ids = BTreeMap::new();
    let mut spec_default = BTreeMap::new();
    for a in &module.annotations {
        if let (
            Some(Operand::IdRef(id)),
            Some(Operand::Decoration(Decoration::SpecId)),
            Some(Operand::LiteralBit32(sid)),
        ) = (a.operands.first(), a.operands.get(1), a.operands.get(2))
        {
            spec_ids.insert(*id, *sid);
        }
    }
    for i in &module.types_global_values {
        let Some(id) = i.result_id else { continue };
        if let Some(sid) = spec_ids.get(&id) {
            let default = match i.class.opcode {
                Op::SpecConstant => match i.operands.first() {
                    Some(Operand::LiteralBit32(v)) => *v,
                    _ => 0,
                },
                Op::SpecConstantTrue => 1,
                _ => 0,
            };
            out.spec
                .push((names.get(&id).cloned().unwrap_or_default(), *sid, default));
            spec_default.insert(id, out.spec.len() - 1);
        }
        if i.class.opcode == Op::SpecConstantComposite
            && decorations_of(&module, id).iter().any(|d| {
                d.operands.get(1) == Some(&Operand::Decoration(Decoration::BuiltIn))
                    && d.operands.get(2) == Some(&Operand::BuiltIn(BuiltIn::WorkgroupSize))
            })
        {
            for (k, op) in i.operands.iter().take(3).enumerate() {
                if let Operand::IdRef(c) = op {
                    out.local_size_spec[k] = spec_ids.get(c).copied();
                    // `layout(local_size_x_id = N)` makes an unnamed constant: name it.
                    if let Some(&j) = spec_default.get(c) {
                        if out.spec[j].0.is_empty() {
                            out.spec[j].0 =
                                ["local_size_x", "local_size_y", "local_size_z"][k].into();
                        }
                    }
                }
            }
        }
    }
    out.spec.sort_by_key(|s| s.1);
    Ok(out)
}

fn main() {
    let manifest = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").unwrap());
    let kernels = manifest.parent().unwrap().join("kernels");
    let shared = kernels.join("shared");
    let out_dir = PathBuf::from(std::env::var("OUT_DIR").unwrap());
    println!("cargo:rerun-if-changed={}", kernels.display());
    println!("cargo:rerun-if-changed={}", shared.display());

    let mut files: Vec<PathBuf> = std::fs::read_dir(&kernels)
        .expect("kernels/ directory")
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "comp"))
        .collect();
    files.sort();
    for f in std::fs::read_dir(&shared).into_iter().flatten().flatten() {
        println!("cargo:rerun-if-changed={}", f.path().display());
    }

    let compiler = glslang::Compiler::acquire().expect("glslang initialisation");
    let mut errors = vec![];
    let mut generated = String::from(
        "// Generated by engine/build.rs from kernels/*.comp. Do not edit.\n\
         use crate::kernel::{Access, BindingInfo, KernelInfo, PushField, SpecConstant};\n\n",
    );
    let mut all = vec![];

    for path in &files {
        println!("cargo:rerun-if-changed={}", path.display());
        let file = path.file_name().unwrap().to_string_lossy().to_string();
        let stem = path.file_stem().unwrap().to_string_lossy().to_string();
        let src = match std::fs::read_to_string(path) {
            Ok(s) => s,
            Err(e) => {
                errors.push(format!("kernels/{file}: {e}"));
                continue;
            }
        };
        for variant in parse_variants(&src, &file, &mut errors) {
            let name = if variant.suffix.is_empty() {
                stem.clone()
            } else {
                format!("{stem}_{}", variant.suffix)
            };
            let words = match compile(compiler, &src, &file, &shared, &variant) {
                Ok(w) => w,
                Err(mut e) => {
                    errors.append(&mut e);
                    continue;
                }
            };
            let r = match reflect(&words) {
                Ok(r) => r,
                Err(e) => {
                    errors.push(format!("kernels/{file} ({name}): {e}"));
                    continue;
                }
            };
            let spv = out_dir.join(format!("{name}.spv"));
            std::fs::write(&spv, bytemuck_words(&words)).unwrap();
            emit(&mut generated, &name, &file, &r, &variant);
            all.push(name);
        }
    }

    if !errors.is_empty() {
        for e in &errors {
            println!("cargo:warning={e}");
        }
        panic!("{} kernel error(s):\n{}", errors.len(), errors.join("\n"));
    }

    writeln!(generated, "/// Every kernel, in file order.").unwrap();
    writeln!(generated, "pub static ALL: &[&KernelInfo] = &[").unwrap();
    for n in &all {
        writeln!(generated, "    &{},", n.to_uppercase()).unwrap();
    }
    writeln!(generated, "];").unwrap();
    std::fs::write(out_dir.join("kernels.rs"), generated).unwrap();
}

fn bytemuck_words(words: &[u32]) -> Vec<u8> {
    words.iter().flat_map(|w| w.to_le_bytes()).collect()
}

fn compile(
    compiler: &glslang::Compiler,
    src: &str,
    file: &str,
    shared: &Path,
    variant: &Variant,
) -> Result<Vec<u32>, Vec<String>> {
    let source = ShaderSource::from(src.to_string());
    let defines: Vec<(&str, Option<&str>)> = variant
        .defines
        .iter()
        .map(|(k, v)| (k.as_str(), Some(v.as_str())))
        .collect();
    let mut includes = SharedIncludes {
        dir: shared.to_path_buf(),
        seen: vec![],
    };
    let options = CompilerOptions {
        source_language: SourceLanguage::GLSL,
        target: Target::Vulkan {
            version: VulkanVersion::Vulkan1_1,
            spirv_version: SpirvVersion::SPIRV1_3,
        },
        version_profile: None,
        ..Default::default()
    };
    let input = ShaderInput::new(
        &source,
        ShaderStage::Compute,
        &options,
        Some(&defines[..]),
        Some(&mut includes),
    )
    .map_err(|e| vec![format!("kernels/{file}: {e}")])?;
    let shader = compiler.create_shader(input).map_err(|e| match e {
        glslang::error::GlslangError::ParseError(log)
        | glslang::error::GlslangError::PreprocessError(log) => {
            let v = locate_errors(&log.log, file);
            if v.is_empty() {
                vec![format!("kernels/{file}: {}", log.log.trim())]
            } else {
                v
            }
        }
        other => vec![format!("kernels/{file}: {other}")],
    })?;
    shader
        .compile()
        .map_err(|e| vec![format!("kernels/{file}: link: {e}")])
}

fn emit(out: &mut String, name: &str, file: &str, r: &Reflected, v: &Variant) {
    let upper = name.to_uppercase();
    let defines: Vec<String> = v
        .defines
        .iter()
        .map(|(k, val)| format!("{k}={val}"))
        .collect();
    writeln!(
        out,
        "/// `kernels/{file}`{}.",
        if defines.is_empty() {
            String::new()
        } else {
            format!(" with {}", defines.join(" "))
        }
    )
    .unwrap();
    writeln!(out, "pub static {upper}: KernelInfo = KernelInfo {{").unwrap();
    writeln!(out, "    name: {name:?},").unwrap();
    writeln!(out, "    file: {file:?},").unwrap();
    writeln!(
        out,
        "    spirv: include_bytes!(concat!(env!(\"OUT_DIR\"), \"/{name}.spv\")),"
    )
    .unwrap();
    writeln!(out, "    bindings: &[").unwrap();
    for (n, set, b, ty, access) in &r.bindings {
        writeln!(
            out,
            "        BindingInfo {{ name: {n:?}, set: {set}, binding: {b}, descriptor_type: {ty}, access: {access} }},"
        )
        .unwrap();
    }
    writeln!(out, "    ],").unwrap();
    writeln!(out, "    push_constant_size: {},", r.push_size).unwrap();
    writeln!(out, "    push_fields: &[").unwrap();
    for (n, off, size) in &r.push_fields {
        writeln!(
            out,
            "        PushField {{ name: {n:?}, offset: {off}, size: {size} }},"
        )
        .unwrap();
    }
    writeln!(out, "    ],").unwrap();
    writeln!(out, "    spec_constants: &[").unwrap();
    for (n, id, d) in &r.spec {
        writeln!(
            out,
            "        SpecConstant {{ name: {n:?}, id: {id}, default: {d} }},"
        )
        .unwrap();
    }
    writeln!(out, "    ],").unwrap();
    writeln!(out, "    local_size: {:?},", r.local_size).unwrap();
    writeln!(out, "    local_size_spec: {:?},", r.local_size_spec).unwrap();
    writeln!(out, "}};\n").unwrap();
}
