//! One VMRD annotation (`Annotations/<id>.xml`, PascalVOC XML with VMRD's relation fields)
//! read into boxes, labels, difficult flags and our graph.
//!
//! Per `<object>`: `name` (class, [`super::classes`]), `bndbox/{xmin,ymin,xmax,ymax}`
//! (1-based inclusive pixels), `index` (the object's id in this image), `father` and
//! `children` (zero or more `<num>`, each the `index` of another object of the image) and
//! an optional `difficult` (0/1). A child lies on its father, so in our convention
//! (`graph[i][j] = 1`: i is blocked by j) `graph[i][j] = 1 ⇔ j ∈ children(i) ⇔
//! i ∈ father(j)`. Every relation should be listed on both sides; the union is taken and
//! each relation listed on one side only is returned as a [`OneSided`].

use std::collections::HashMap;
use std::path::Path;

use roxmltree::{Document, Node};

use super::classes;
use crate::build::OneSided;
use crate::error::{DataError, Result};
use crate::graph::Graph;
use crate::limits::MAX_OBJECTS;

/// One `<object>` of an annotation.
#[derive(Clone, Debug, PartialEq)]
pub struct Object {
    /// VMRD class index (1..=31).
    pub label: u32,
    /// `bndbox` as written: 1-based inclusive `[xmin, ymin, xmax, ymax]`.
    pub bndbox: [f32; 4],
    /// The object's `index`.
    pub index: u32,
    /// The `index` values listed under `father` (the objects this one lies on).
    pub father: Vec<u32>,
    /// The `index` values listed under `children` (the objects lying on this one).
    pub children: Vec<u32>,
    /// `difficult` (absent: false).
    pub difficult: bool,
}

impl Object {
    /// The box as the VMRN loader reads it and the manifest stores it: 1 subtracted from
    /// each coordinate, so 0-based with x2/y2 the last pixel inside the box.
    pub fn box_0based(&self) -> [f32; 4] {
        self.bndbox.map(|v| v - 1.0)
    }
}

/// A parsed annotation.
#[derive(Clone, Debug, PartialEq)]
pub struct Annotation {
    /// `size/{width,height}` when the file has them.
    pub size: Option<(u32, u32)>,
    /// The objects in file order.
    pub objects: Vec<Object>,
}

/// `object 2 (index 7)`: how messages name an object.
fn describe(position: usize, index: Option<u32>) -> String {
    match index {
        Some(index) => format!("object {} (index {index})", position + 1),
        None => format!("object {}", position + 1),
    }
}

fn child<'a, 'i>(node: Node<'a, 'i>, tag: &str) -> Option<Node<'a, 'i>> {
    node.children().find(|c| c.has_tag_name(tag))
}

/// The trimmed text of element `tag` under `node`; `None` when the element is absent.
fn text_of<'a>(node: Node<'a, '_>, tag: &str) -> Option<&'a str> {
    child(node, tag).map(|c| c.text().unwrap_or("").trim())
}

/// Parses the text of an annotation; `path` names the file in errors.
pub fn parse(text: &str, path: &Path) -> Result<Annotation> {
    let bad = |problem: String| DataError::Xml {
        path: path.to_path_buf(),
        problem,
    };
    let doc = Document::parse(text).map_err(|e| bad(format!("not well-formed XML: {e}")))?;
    let root = doc.root_element();
    if !root.has_tag_name("annotation") {
        return Err(bad(format!(
            "the root element is <{}>, not <annotation>",
            root.tag_name().name()
        )));
    }
    let size = match child(root, "size") {
        None => None,
        Some(size) => {
            let side = |tag: &str| -> Result<u32> {
                let t = text_of(size, tag).ok_or_else(|| bad(format!("<size> has no <{tag}>")))?;
                t.parse()
                    .map_err(|_| bad(format!("<size><{tag}> `{t}` is not a whole number")))
            };
            Some((side("width")?, side("height")?))
        }
    };
    let nodes: Vec<Node> = root
        .children()
        .filter(|c| c.has_tag_name("object"))
        .collect();
    if nodes.len() > MAX_OBJECTS {
        return Err(DataError::TooLarge {
            path: path.to_path_buf(),
            problem: format!(
                "the annotation has {} objects, more than the limit of {MAX_OBJECTS} objects \
                 per view (MAX_OBJECTS)",
                nodes.len()
            ),
        });
    }
    let mut objects = Vec::with_capacity(nodes.len());
    for (position, node) in nodes.into_iter().enumerate() {
        objects.push(parse_object(node, position, path)?);
    }
    Ok(Annotation { size, objects })
}

fn parse_object(node: Node, position: usize, path: &Path) -> Result<Object> {
    let bad = |index: Option<u32>, problem: String| DataError::Xml {
        path: path.to_path_buf(),
        problem: format!("{}: {problem}", describe(position, index)),
    };
    let index_text = text_of(node, "index").ok_or_else(|| bad(None, "no <index>".into()))?;
    let number: u32 = index_text.parse().map_err(|_| {
        bad(
            None,
            format!("<index> `{index_text}` is not a whole number"),
        )
    })?;
    let index = Some(number);
    let name = text_of(node, "name").ok_or_else(|| bad(index, "no <name>".into()))?;
    let label = classes::index(name).ok_or_else(|| DataError::UnknownClass {
        path: path.to_path_buf(),
        object: describe(position, index),
        name: name.to_string(),
    })?;
    let bndbox = child(node, "bndbox").ok_or_else(|| bad(index, "no <bndbox>".into()))?;
    let mut corners = [0f32; 4];
    for (k, tag) in ["xmin", "ymin", "xmax", "ymax"].into_iter().enumerate() {
        let t = text_of(bndbox, tag).ok_or_else(|| bad(index, format!("no <bndbox><{tag}>")))?;
        corners[k] = t
            .parse::<f32>()
            .ok()
            .filter(|v| v.is_finite())
            .ok_or_else(|| bad(index, format!("<bndbox><{tag}> `{t}` is not a number")))?;
    }
    let [xmin, ymin, xmax, ymax] = corners;
    if xmin > xmax || ymin > ymax {
        return Err(bad(
            index,
            format!("<bndbox> [{xmin}, {ymin}, {xmax}, {ymax}] has xmax < xmin or ymax < ymin"),
        ));
    }
    let ids = |tag: &str| -> Result<Vec<u32>> {
        let Some(list) = child(node, tag) else {
            return Ok(Vec::new());
        };
        list.children()
            .filter(|c| c.has_tag_name("num"))
            .map(|c| {
                let t = c.text().unwrap_or("").trim();
                t.parse().map_err(|_| {
                    bad(
                        index,
                        format!("a <{tag}><num> `{t}` is not a whole number (an object index)"),
                    )
                })
            })
            .collect()
    };
    let difficult = match text_of(node, "difficult") {
        None | Some("0") => false,
        Some("1") => true,
        Some(t) => return Err(bad(index, format!("<difficult> `{t}` is not 0 or 1"))),
    };
    Ok(Object {
        label,
        bndbox: corners,
        index: number,
        father: ids("father")?,
        children: ids("children")?,
        difficult,
    })
}

impl Annotation {
    /// The graph in our convention (objects in file order) and the relations listed on one
    /// side only (`id` is the record id they are reported under). A duplicate `index`, a
    /// `father` / `children` entry that names no object of the image, and an object listed
    /// as its own father or child are errors naming `path`.
    pub fn graph(&self, id: &str, path: &Path) -> Result<(Graph, Vec<OneSided>)> {
        let bad = |problem: String| DataError::Xml {
            path: path.to_path_buf(),
            problem,
        };
        let mut position: HashMap<u32, usize> = HashMap::with_capacity(self.objects.len());
        for (p, o) in self.objects.iter().enumerate() {
            if let Some(first) = position.insert(o.index, p) {
                return Err(bad(format!(
                    "{} has the same index as {}",
                    describe(p, Some(o.index)),
                    describe(first, Some(o.index))
                )));
            }
        }
        let n = self.objects.len();
        // 1: from `children` of the lower object, 2: from `father` of the upper one.
        let mut sides = vec![vec![0u8; n]; n];
        for (p, o) in self.objects.iter().enumerate() {
            for (tag, list, bit) in [("children", &o.children, 1u8), ("father", &o.father, 2)] {
                for &other in list {
                    let Some(&q) = position.get(&other) else {
                        let mut known: Vec<u32> = self.objects.iter().map(|o| o.index).collect();
                        known.sort_unstable();
                        let known: Vec<String> = known.iter().map(u32::to_string).collect();
                        return Err(bad(format!(
                            "{}: {tag} {other} names no object of this image (indices: {})",
                            describe(p, Some(o.index)),
                            known.join(", ")
                        )));
                    };
                    if q == p {
                        return Err(bad(format!(
                            "{}: lists itself under <{tag}>",
                            describe(p, Some(o.index))
                        )));
                    }
                    // children(p) ∋ q: q lies on p; father(p) ∋ q: p lies on q.
                    let (lower, upper) = if bit == 1 { (p, q) } else { (q, p) };
                    sides[lower][upper] |= bit;
                }
            }
        }
        let mut one_sided = Vec::new();
        let graph = sides
            .iter()
            .enumerate()
            .map(|(lower, row)| {
                row.iter()
                    .enumerate()
                    .map(|(upper, &s)| {
                        if s == 1 || s == 2 {
                            one_sided.push(OneSided {
                                id: id.to_string(),
                                upper: self.objects[upper].index,
                                lower: self.objects[lower].index,
                                listed_in: if s == 1 { "children" } else { "father" }.into(),
                            });
                        }
                        u8::from(s != 0)
                    })
                    .collect()
            })
            .collect();
        Ok((graph, one_sided))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn object(name: &str, index: u32, father: &[u32], children: &[u32]) -> String {
        let list =
            |ids: &[u32]| -> String { ids.iter().map(|i| format!("<num>{i}</num>")).collect() };
        format!(
            "<object><name>{name}</name><bndbox><xmin>1</xmin><ymin>2</ymin><xmax>10</xmax>\
             <ymax>12</ymax></bndbox><index>{index}</index><father>{}</father>\
             <children>{}</children></object>",
            list(father),
            list(children)
        )
    }

    fn annotation(objects: &[String]) -> String {
        format!(
            "<annotation><size><width>32</width><height>24</height></size>{}</annotation>",
            objects.concat()
        )
    }

    #[test]
    fn both_sides_union_and_one_sided_relations() {
        // 5 lies on 3 (both lists), 7 lies on 5 (only in children of 5).
        let text = annotation(&[
            object("box", 3, &[], &[5]),
            object("Cup", 5, &[3], &[7]),
            object("apple", 7, &[], &[]),
        ]);
        let a = parse(&text, Path::new("a.xml")).unwrap();
        assert_eq!(a.size, Some((32, 24)));
        assert_eq!(
            a.objects.iter().map(|o| o.label).collect::<Vec<_>>(),
            vec![1, 18, 6]
        );
        assert_eq!(a.objects[0].box_0based(), [0.0, 1.0, 9.0, 11.0]);
        let (g, one) = a.graph("vmrd/x", Path::new("a.xml")).unwrap();
        assert_eq!(g, vec![vec![0, 1, 0], vec![0, 0, 1], vec![0, 0, 0]]);
        assert_eq!(
            one,
            vec![OneSided {
                id: "vmrd/x".into(),
                upper: 7,
                lower: 5,
                listed_in: "children".into()
            }]
        );
    }

    #[test]
    fn bad_objects_name_the_object() {
        let p = Path::new("a.xml");
        let err = |text: &str| parse(text, p).unwrap_err().to_string();
        let graph_err = |text: &str| {
            parse(text, p)
                .unwrap()
                .graph("vmrd/x", p)
                .unwrap_err()
                .to_string()
        };
        let e = err(&annotation(&[object("mug", 4, &[], &[])]));
        assert_eq!(
            e,
            "a.xml: object 1 (index 4): unknown class `mug` (not one of the 31 VMRD classes)"
        );
        let e = graph_err(&annotation(&[
            object("box", 1, &[9], &[]),
            object("pen", 2, &[], &[]),
        ]));
        assert!(
            e.contains(
                "a.xml: object 1 (index 1): father 9 names no object of this image (indices: 1, 2)"
            ),
            "{e}"
        );
        let e = graph_err(&annotation(&[
            object("box", 1, &[], &[]),
            object("pen", 1, &[], &[]),
        ]));
        assert!(
            e.contains("object 2 (index 1) has the same index as object 1"),
            "{e}"
        );
        let e = graph_err(&annotation(&[object("box", 1, &[1], &[])]));
        assert!(e.contains("lists itself under <father>"), "{e}");
        let e = err("<annotation><object><name>box</name></annotation>");
        assert!(e.starts_with("a.xml: not well-formed XML: "), "{e}");
        let e = err(&annotation(&[
            object("box", 1, &[], &[]).replace("<xmax>10", "<xmax>x")
        ]));
        assert!(
            e.contains("object 1 (index 1): <bndbox><xmax> `x` is not a number"),
            "{e}"
        );
        let e = err(&annotation(&[
            object("box", 1, &[], &[]).replace("<index>1</index>", "")
        ]));
        assert!(e.contains("a.xml: object 1: no <index>"), "{e}");
        let e = err("<voc/>");
        assert!(e.contains("the root element is <voc>"), "{e}");
    }
}
