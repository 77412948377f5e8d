//! The naga side of the WGSL variants test: validation with an adapter's capabilities and
//! the check of an entry point's bindings against its launcher's declaration.
use crate::gpu::{Access, Bindings, Defines, KernelSpec, Slot};
use naga::valid::{Capabilities, ModuleInfo, ValidationFlags, Validator};
use std::collections::HashSet;

#[derive(Default)]
pub(super) struct Checker {
    seen: HashSet<String>,
    /// The last text validated (with its capabilities): a launcher's passes share one module.
    last: Option<(String, Validated)>,
    modules: usize,
    entry_checks: usize,
}

pub(super) struct Validated {
    module: naga::Module,
    info: ModuleInfo,
}

impl Checker {
    /// Validates `spec`'s WGSL with the capabilities an adapter that picks it grants (SUBGROUP
    /// only for subgroup variants, so the others are proven to need none) and checks the
    /// bindings of its entry point against `spec.bindings`.
    pub(super) fn check(&mut self, spec: &KernelSpec, label: &str, subgroups: bool) {
        let text = spec.wgsl();
        let key = format!("{subgroups} {} {text}", spec.entry);
        if !self.seen.insert(key) {
            return;
        }
        let module_key = format!("{subgroups} {text}");
        if self
            .last
            .as_ref()
            .is_none_or(|(last, _)| *last != module_key)
        {
            let v = validate(&text, label, subgroups);
            self.last = Some((module_key, v));
            self.modules += 1;
        }
        check_bindings(&self.last.as_ref().unwrap().1, spec, label);
        self.entry_checks += 1;
    }

    /// The entry points of the module `check` validated last.
    pub(super) fn last_entry_points(&self) -> Vec<&str> {
        let Some((_, v)) = &self.last else {
            return Vec::new();
        };
        v.module
            .entry_points
            .iter()
            .map(|e| e.name.as_str())
            .collect()
    }

    pub(super) fn report(&self, what: &str) {
        println!(
            "{what}: validated {} WGSL modules with naga, {} entry-point binding checks",
            self.modules, self.entry_checks
        );
    }
}

pub(super) fn validate(text: &str, label: &str, subgroups: bool) -> Validated {
    let module = naga::front::wgsl::parse_str(text).unwrap_or_else(|e| {
        panic!(
            "{label}: WGSL does not parse\n{}",
            e.emit_to_string_with_path(text, label)
        )
    });
    // unpack2x16float needs SHADER_FLOAT16_IN_FLOAT32, which wgpu grants every adapter with
    // the downlevel flag SHADER_F16_IN_F32 (all WebGPU-compliant ones).
    let mut caps = Capabilities::SHADER_FLOAT16_IN_FLOAT32;
    caps.set(Capabilities::SUBGROUP, subgroups);
    // ValidationFlags::all() is what wgpu-core validates a shader module with.
    let info = Validator::new(ValidationFlags::all(), caps)
        .validate(&module)
        .unwrap_or_else(|e| {
            panic!(
                "{label}: invalid WGSL\n{}",
                e.emit_to_string_with_path(text, label)
            )
        });
    Validated { module, info }
}

/// What a launcher's binding slot must be, as the WGSL declares it.
fn declared_kind(module: &naga::Module, var: &naga::GlobalVariable) -> Option<Access> {
    use naga::{AddressSpace, ImageClass, StorageAccess, StorageFormat, TypeInner};
    match var.space {
        AddressSpace::Storage { access } if access.contains(StorageAccess::STORE) => {
            Some(Access::ReadWrite)
        }
        AddressSpace::Storage { .. } => Some(Access::Read),
        AddressSpace::Handle => match module.types[var.ty].inner {
            TypeInner::Image {
                dim: naga::ImageDimension::D2,
                arrayed: false,
                class: ImageClass::Storage { format, access },
            } => match (format, access) {
                (StorageFormat::Rgba32Float, StorageAccess::LOAD) => Some(Access::Texture),
                (StorageFormat::Rgba32Uint, StorageAccess::LOAD) => Some(Access::TextureU32),
                (StorageFormat::Rgba32Float, StorageAccess::STORE) => Some(Access::TextureWrite),
                _ => None,
            },
            _ => None,
        },
        _ => None,
    }
}

/// Whether the WGSL variable `var_name` is the launcher's `slot`: the same name, or the name
/// with `4` appended for a vec4 view of the same buffer.
fn names_match(var_name: &str, slot: &Slot) -> bool {
    var_name
        .strip_prefix(slot.name)
        .is_some_and(|rest| rest.is_empty() || rest == "4")
}

/// Every global the entry point uses is in group 0 and either the uniform at binding 0 or a
/// slot of `spec.bindings` of the same kind and name; every slot is declared in the module
/// with its kind and name (a variant may leave a slot unused: the launcher binds a stand-in,
/// which wgpu allows, but a slot the WGSL lacks or declares otherwise is a stale declaration).
fn check_bindings(v: &Validated, spec: &KernelSpec, label: &str) {
    let index = v
        .module
        .entry_points
        .iter()
        .position(|e| e.name == spec.entry)
        .unwrap_or_else(|| {
            panic!(
                "{label}: the launcher dispatches {}, which the WGSL lacks",
                spec.entry
            )
        });
    let uses = v.info.get_entry_point(index);
    let slots = spec.bindings.slots();
    // (binding, kind, name) of every global of group 0 the module declares.
    let mut declared_in_module = Vec::new();
    for (handle, var) in v.module.global_variables.iter() {
        let Some(slot) = &var.binding else { continue };
        let kind = declared_kind(&v.module, var);
        let name = var.name.as_deref().unwrap_or("?");
        declared_in_module.push((slot.binding, kind, name));
        if uses[handle].is_empty() {
            continue;
        }
        let at = format!(
            "{label}: {} uses {name} @binding({})",
            spec.entry, slot.binding
        );
        assert_eq!(slot.group, 0, "{at}: not in group 0");
        if slot.binding == 0 {
            assert_eq!(
                var.space,
                naga::AddressSpace::Uniform,
                "{at}: not the uniform"
            );
            continue;
        }
        let declared = slots
            .get(slot.binding as usize - 1)
            .unwrap_or_else(|| panic!("{at}, the launcher declares {} bindings", slots.len()));
        assert_eq!(
            kind,
            Some(declared.access),
            "{at}: the WGSL declares {kind:?}, the launcher {:?} ({})",
            declared.access,
            declared.name
        );
        assert!(
            names_match(name, declared),
            "{at}: the launcher names binding {} {:?}",
            slot.binding,
            declared.name
        );
    }
    for (i, slot) in slots.iter().enumerate() {
        let binding = i as u32 + 1;
        assert!(
            declared_in_module
                .iter()
                .any(|&(b, kind, name)| b == binding
                    && kind == Some(slot.access)
                    && names_match(name, slot)),
            "{label}: {} declares binding {binding} as {:?} {:?}, which the WGSL has not",
            spec.entry,
            slot.access,
            slot.name
        );
    }
}

pub(super) fn spec<'a>(
    family: &'static str,
    source: &'static str,
    entry: &'static str,
    defines: &'a [(&'static str, String)],
    bindings: &'a [Slot],
) -> KernelSpec<'a> {
    KernelSpec {
        family,
        source,
        entry,
        defines: Defines::Given(defines),
        bindings: Bindings(bindings),
    }
}

pub(super) fn iproduct2<A: Copy, B: Copy>(a: [A; 2], b: [B; 2]) -> Vec<(A, B)> {
    a.iter()
        .flat_map(|&x| b.iter().map(move |&y| (x, y)))
        .collect()
}

pub(super) fn iproduct3<A: Copy, B: Copy, C: Copy>(
    a: [A; 2],
    b: [B; 2],
    c: [C; 2],
) -> Vec<(A, B, C)> {
    iproduct2(a, b)
        .into_iter()
        .flat_map(|(x, y)| c.iter().map(move |&z| (x, y, z)))
        .collect()
}

pub(super) fn iproduct4<A: Copy, B: Copy, C: Copy, D: Copy>(
    a: [A; 2],
    b: [B; 2],
    c: [C; 2],
    d: [D; 2],
) -> Vec<(A, B, C, D)> {
    iproduct3(a, b, c)
        .into_iter()
        .flat_map(|(x, y, z)| d.iter().map(move |&w| (x, y, z, w)))
        .collect()
}
