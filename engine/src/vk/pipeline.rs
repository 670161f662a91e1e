//! Compute pipelines built from reflected kernels. Descriptor-set layouts and push-constant
//! ranges come from [`KernelInfo`]; pipelines are cached per (kernel, specialization).

use std::io::Cursor;

use ash::vk;

use super::Shared;
use crate::error::{Error, Result, VkResultExt};
use crate::kernel::KernelInfo;

#[derive(Clone, PartialEq, Eq, Hash, Debug)]
pub(crate) struct Key {
    pub name: &'static str,
    pub spec: Vec<(u32, u32)>,
    pub full_subgroups: bool,
}

#[derive(Clone, Copy)]
pub(crate) struct Pipeline {
    pub pipeline: vk::Pipeline,
    pub layout: vk::PipelineLayout,
    pub set_layout: vk::DescriptorSetLayout,
}

impl Pipeline {
    pub(crate) unsafe fn destroy(&self, device: &ash::Device) {
        device.destroy_pipeline(self.pipeline, None);
        device.destroy_pipeline_layout(self.layout, None);
        device.destroy_descriptor_set_layout(self.set_layout, None);
    }
}

fn kernel_err(k: &KernelInfo, msg: impl Into<String>) -> Error {
    Error::Kernel {
        kernel: k.name,
        msg: msg.into(),
    }
}

/// Resolves specialization constants given by name to (id, value), rejecting unknown names.
pub(crate) fn resolve_spec(
    k: &'static KernelInfo,
    spec: &[(String, u32)],
) -> Result<Vec<(u32, u32)>> {
    let mut out = vec![];
    for (name, v) in spec {
        let sc = k
            .spec_constant(name)
            .ok_or_else(|| kernel_err(k, format!("no specialization constant `{name}`")))?;
        out.push((sc.id, *v));
    }
    out.sort();
    out.dedup_by_key(|e| e.0);
    Ok(out)
}

pub(crate) fn descriptor_type(k: &KernelInfo, t: u32) -> Result<vk::DescriptorType> {
    let t = vk::DescriptorType::from_raw(t as i32);
    match t {
        vk::DescriptorType::STORAGE_BUFFER
        | vk::DescriptorType::UNIFORM_BUFFER
        | vk::DescriptorType::UNIFORM_TEXEL_BUFFER
        | vk::DescriptorType::STORAGE_TEXEL_BUFFER => Ok(t),
        other => Err(kernel_err(
            k,
            format!("descriptor type {other:?} is not supported"),
        )),
    }
}

impl Shared {
    pub(crate) fn pipeline(&self, k: &'static KernelInfo, key: &Key) -> Result<Pipeline> {
        if let Some(p) = self.pipelines.lock().ok().and_then(|p| p.get(key).copied()) {
            return Ok(p);
        }
        let p = unsafe { self.create_pipeline(k, key)? };
        if let Ok(mut cache) = self.pipelines.lock() {
            cache.insert(key.clone(), p);
        }
        Ok(p)
    }

    unsafe fn create_pipeline(&self, k: &'static KernelInfo, key: &Key) -> Result<Pipeline> {
        let d = &self.device;
        if let Some(b) = k.bindings.iter().find(|b| b.set != 0) {
            return Err(kernel_err(
                k,
                format!(
                    "binding `{}` is in set {}; only set 0 is used",
                    b.name, b.set
                ),
            ));
        }
        let mut lb = vec![];
        for b in k.bindings {
            lb.push(
                vk::DescriptorSetLayoutBinding::default()
                    .binding(b.binding)
                    .descriptor_type(descriptor_type(k, b.descriptor_type)?)
                    .descriptor_count(1)
                    .stage_flags(vk::ShaderStageFlags::COMPUTE),
            );
        }
        let set_layout = d
            .create_descriptor_set_layout(
                &vk::DescriptorSetLayoutCreateInfo::default().bindings(&lb),
                None,
            )
            .vk("vkCreateDescriptorSetLayout")?;
        if k.push_constant_size > self.info.max_push_constants {
            d.destroy_descriptor_set_layout(set_layout, None);
            return Err(kernel_err(
                k,
                format!(
                    "{} bytes of push constants exceed the device's {}",
                    k.push_constant_size, self.info.max_push_constants
                ),
            ));
        }
        let ranges = [vk::PushConstantRange::default()
            .stage_flags(vk::ShaderStageFlags::COMPUTE)
            .offset(0)
            .size(k.push_constant_size)];
        let layouts = [set_layout];
        let mut lci = vk::PipelineLayoutCreateInfo::default().set_layouts(&layouts);
        if k.push_constant_size > 0 {
            lci = lci.push_constant_ranges(&ranges);
        }
        let layout = match d.create_pipeline_layout(&lci, None) {
            Ok(l) => l,
            Err(e) => {
                d.destroy_descriptor_set_layout(set_layout, None);
                return Err(Error::Vk {
                    call: "vkCreatePipelineLayout",
                    result: e,
                });
            }
        };
        let words = ash::util::read_spv(&mut Cursor::new(k.spirv))
            .map_err(|e| kernel_err(k, format!("embedded SPIR-V: {e}")))?;
        let module = d
            .create_shader_module(&vk::ShaderModuleCreateInfo::default().code(&words), None)
            .vk("vkCreateShaderModule")?;
        let entries: Vec<vk::SpecializationMapEntry> = key
            .spec
            .iter()
            .enumerate()
            .map(|(i, (id, _))| vk::SpecializationMapEntry {
                constant_id: *id,
                offset: (i * 4) as u32,
                size: 4,
            })
            .collect();
        let data: Vec<u8> = key.spec.iter().flat_map(|(_, v)| v.to_le_bytes()).collect();
        let spec = vk::SpecializationInfo::default()
            .map_entries(&entries)
            .data(&data);
        let mut stage = vk::PipelineShaderStageCreateInfo::default()
            .stage(vk::ShaderStageFlags::COMPUTE)
            .module(module)
            .name(c"main");
        if !entries.is_empty() {
            stage = stage.specialization_info(&spec);
        }
        if key.full_subgroups && self.info.full_subgroups {
            stage = stage.flags(vk::PipelineShaderStageCreateFlags::REQUIRE_FULL_SUBGROUPS);
        }
        let ci = [vk::ComputePipelineCreateInfo::default()
            .stage(stage)
            .layout(layout)];
        let res = d.create_compute_pipelines(vk::PipelineCache::null(), &ci, None);
        d.destroy_shader_module(module, None);
        match res {
            Ok(p) => Ok(Pipeline {
                pipeline: p[0],
                layout,
                set_layout,
            }),
            Err((_, e)) => {
                d.destroy_pipeline_layout(layout, None);
                d.destroy_descriptor_set_layout(set_layout, None);
                Err(kernel_err(
                    k,
                    format!("vkCreateComputePipelines failed: {e}"),
                ))
            }
        }
    }
}
