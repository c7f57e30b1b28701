//! The one place the engine meets the domain: the list of stage kinds. Everything
//! else in the engine sees stages only through `stages::api`.

pub use stages::api::StageKind;

pub fn kinds() -> Vec<StageKind> {
    stages::registry()
}

pub fn find(name: &str) -> Option<StageKind> {
    kinds().into_iter().find(|k| k.name == name)
}
