//! The part classes: the 13 RoboCup@Work parts of the paper, plus any the operator adds.

use serde::{Deserialize, Serialize};

/// The 13 RoboCup@Work classes in the authors' id order (`classDefinitions.py`).
pub const ROBOCUP_CLASSES: [&str; 13] = [
    "Axis",
    "Bearing",
    "Bearing_Box",
    "Distance_Tube",
    "F20_20_B",
    "F20_20_G",
    "M20",
    "M20_100",
    "M30",
    "Motor",
    "R20",
    "S40_40_B",
    "S40_40_G",
];

/// Index of a class in a [`ClassTable`]. Stable within one dataset or model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct ClassId(pub u32);

impl ClassId {
    pub fn index(self) -> usize {
        self.0 as usize
    }
}

/// An ordered list of class names; a class's id is its position.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ClassTable {
    names: Vec<String>,
}

impl Default for ClassTable {
    fn default() -> Self {
        Self::robocup()
    }
}

impl ClassTable {
    pub fn new(names: Vec<String>) -> Self {
        Self { names }
    }

    pub fn robocup() -> Self {
        Self::new(ROBOCUP_CLASSES.iter().map(|s| s.to_string()).collect())
    }

    pub fn len(&self) -> usize {
        self.names.len()
    }

    pub fn is_empty(&self) -> bool {
        self.names.is_empty()
    }

    pub fn names(&self) -> &[String] {
        &self.names
    }

    pub fn name(&self, id: ClassId) -> Option<&str> {
        self.names.get(id.index()).map(String::as_str)
    }

    /// Exact match first, then case-insensitive (operators type `distance_tube`).
    pub fn id(&self, name: &str) -> Option<ClassId> {
        self.names
            .iter()
            .position(|n| n == name)
            .or_else(|| self.names.iter().position(|n| n.eq_ignore_ascii_case(name)))
            .map(|i| ClassId(i as u32))
    }

    /// The id of `name`, adding it at the end when it is new.
    pub fn intern(&mut self, name: &str) -> ClassId {
        if let Some(id) = self.id(name) {
            return id;
        }
        self.names.push(name.to_string());
        ClassId(self.names.len() as u32 - 1)
    }

    pub fn ids(&self) -> impl Iterator<Item = ClassId> {
        (0..self.names.len() as u32).map(ClassId)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn robocup_table_has_the_papers_ids() {
        let t = ClassTable::robocup();
        assert_eq!(t.len(), 13);
        assert_eq!(t.id("Distance_Tube"), Some(ClassId(3)));
        assert_eq!(t.id("s40_40_g"), Some(ClassId(12)));
        assert_eq!(t.name(ClassId(9)), Some("Motor"));
        assert_eq!(t.id("Nothing"), None);
    }

    #[test]
    fn intern_adds_new_names_once() {
        let mut t = ClassTable::robocup();
        let a = t.intern("Gear_42");
        let b = t.intern("Gear_42");
        assert_eq!(a, b);
        assert_eq!(a, ClassId(13));
        assert_eq!(t.len(), 14);
    }
}
